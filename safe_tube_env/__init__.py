"""safe_tube_env: safe planning and control under uncertainty for self-driving.

The package registers the Gymnasium environments ``SafeTube-v0`` (pass ``scenario=...``) and
the per-scenario ids ``SafeTube-Overtake-v0``, ``SafeTube-Intersection-v0``,
``SafeTube-Curve-v0`` and ``SafeTube-Random-v0`` with Gymnasium when Gymnasium is imported (at
once if it already is); ``gymnasium.make("SafeTube-v0", scenario="commonroad",
scenario_file=PATH)`` replays a CommonRoad scenario file (``docs/commonroad.md``). Importing the
package does not import Gymnasium, so the core math modules (dynamics, geometry, road,
perception, prediction, planning, learning, control, backup_envelope) and the shield core
:mod:`safe_tube_env.shield` load without it (``tests/test_layering.py``).

Docstrings cite the design document as "DESIGN §N": its section N, in ``docs/design.md``.
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import importlib.util
import sys
from collections.abc import Sequence
from types import ModuleType

__version__ = "0.1.0"

_ENTRY = "safe_tube_env.envs.safe_tube_env:SafeTubeEnv"
_IDS = {
    "SafeTube-v0": None,
    "SafeTube-Overtake-v0": "overtake",
    "SafeTube-Intersection-v0": "intersection",
    "SafeTube-Curve-v0": "curve",
    "SafeTube-Random-v0": "random",
}


def _register() -> None:
    """Register the environment ids with Gymnasium (imports it)."""
    try:
        from gymnasium.envs.registration import register, registry
    except ImportError:  # pragma: no cover - gymnasium is a hard dependency
        return
    for env_id, scenario in _IDS.items():
        if env_id in registry:
            continue
        kwargs = {} if scenario is None else {"scenario": scenario}
        register(id=env_id, entry_point=_ENTRY, kwargs=kwargs, max_episode_steps=None)


class _RegisterWhenImported(importlib.abc.MetaPathFinder):
    """Finds no module itself: runs :func:`_register` once ``gymnasium`` has been imported."""

    def find_spec(
        self, fullname: str, path: Sequence[str] | None, target: ModuleType | None = None
    ) -> importlib.machinery.ModuleSpec | None:
        if fullname != "gymnasium":
            return None
        if self in sys.meta_path:
            sys.meta_path.remove(self)
        spec = importlib.util.find_spec(fullname)
        loader = None if spec is None else spec.loader
        if loader is None or not hasattr(loader, "exec_module"):
            return spec
        run = loader.exec_module

        def exec_module(module: ModuleType) -> None:
            run(module)
            _register()

        loader.exec_module = exec_module  # type: ignore[method-assign]
        return spec


if "gymnasium" in sys.modules:
    _register()
else:
    sys.meta_path.insert(0, _RegisterWhenImported())

__all__ = ["__version__"]
