"""Road maps from files: the CommonRoad scenario reader (pure standard library + numpy)."""
