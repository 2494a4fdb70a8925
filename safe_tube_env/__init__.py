"""safe_tube_env: safe planning and control under uncertainty for self-driving.

Importing the package registers the Gymnasium environments ``SafeTube-v0`` (pass
``scenario=...``) and the per-scenario ids ``SafeTube-Overtake-v0``,
``SafeTube-Intersection-v0``, ``SafeTube-Curve-v0`` and ``SafeTube-Random-v0``;
``gymnasium.make("SafeTube-v0", scenario="commonroad", scenario_file=PATH)`` replays a
CommonRoad scenario file (``docs/commonroad.md``).
The core math modules (dynamics, geometry, road, perception, prediction, planning, learning,
control, backup_envelope) import no gymnasium (``tests/test_layering.py``); the registration
below is the only reason this file imports it.

Docstrings cite the design document as "DESIGN §N": its section N, in ``docs/design.md``.
"""

from __future__ import annotations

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
    try:
        from gymnasium.envs.registration import register, registry
    except ImportError:  # pragma: no cover - gymnasium is a hard dependency
        return
    for env_id, scenario in _IDS.items():
        if env_id in registry:
            continue
        kwargs = {} if scenario is None else {"scenario": scenario}
        register(id=env_id, entry_point=_ENTRY, kwargs=kwargs, max_episode_steps=None)


_register()

__all__ = ["__version__"]
