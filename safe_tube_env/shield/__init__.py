"""The shield core: the safety filter without Gymnasium (DESIGN §2-§5).

:class:`SafetyFilter` projects a policy's command (or the Frenet plan's tracking) into the
robust safe set of the tube MPC, one :meth:`SafetyFilter.project` call per control step; the
Gymnasium wrappers of :mod:`safe_tube_env.wrappers` run it inside an env. This package imports
neither Gymnasium nor highway-env, torch or stable-baselines3.

Modules: :mod:`~safe_tube_env.shield.config` (:class:`ShieldConfig`),
:mod:`~safe_tube_env.shield.types` (results, certificates, decisions),
:mod:`~safe_tube_env.shield.state` (the episode state), :mod:`~safe_tube_env.shield.plan`
(the Frenet plan step), :mod:`~safe_tube_env.shield.region` (reference, tube extent, IRIS),
:mod:`~safe_tube_env.shield.candidate` (the MPC solves), :mod:`~safe_tube_env.shield.backups`
(backups and their verification), :mod:`~safe_tube_env.shield.faults` (faults of the
perception), :mod:`~safe_tube_env.shield.rules` (the decision ladder),
:mod:`~safe_tube_env.shield.filter` (one step, top to bottom).
"""

from safe_tube_env.shield.config import (
    BACKUP_MODES,
    LADDER,
    LANE_HEADING_ERROR,
    LANE_YAW_RATE,
    PAPER_PIPELINE,
    RULE_NAMES,
    SHIELD_GP,
    MPCOptions,
    ShieldConfig,
    replace_config,
)
from safe_tube_env.shield.filter import SafetyFilter
from safe_tube_env.shield.state import CommittedBackup, ShieldState
from safe_tube_env.shield.types import (
    STATUSES,
    Certificate,
    Decision,
    FilterResult,
    FreeRegion,
    Trajectory,
)

__all__ = [
    "BACKUP_MODES",
    "LADDER",
    "LANE_HEADING_ERROR",
    "LANE_YAW_RATE",
    "PAPER_PIPELINE",
    "RULE_NAMES",
    "SHIELD_GP",
    "STATUSES",
    "Certificate",
    "CommittedBackup",
    "Decision",
    "FilterResult",
    "FreeRegion",
    "MPCOptions",
    "SafetyFilter",
    "ShieldConfig",
    "ShieldState",
    "Trajectory",
    "replace_config",
]
