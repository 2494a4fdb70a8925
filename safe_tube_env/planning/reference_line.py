"""Reference lines and roads, re-exported from :mod:`safe_tube_env.road.reference_line`.

The import path of the planning package; the definitions live in the road package, below both
prediction and planning.
"""

from __future__ import annotations

from safe_tube_env.road.reference_line import ReferenceLine, Road, Segment

__all__ = ["ReferenceLine", "Road", "Segment"]
