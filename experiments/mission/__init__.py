"""One autonomous mission: its configuration, the loop, its outputs.

``from experiments.mission import MissionConfig, run_mission`` is all most callers need.
"""

from experiments.compilation import enable_compilation_cache
from experiments.mission.config import (
    ESTIMATORS,
    REWARD_VARIANTS,
    MissionConfig,
    add_mission_options,
    config_from_args,
    resolve_world,
)
from experiments.mission.loop import Decision, Mission, run_mission
from experiments.mission.outputs import (
    METRIC_KEYS,
    TIMING_KEYS,
    MissionResult,
    load_metrics,
    write_json_atomic,
    write_outputs,
)

__all__ = [
    "ESTIMATORS",
    "METRIC_KEYS",
    "REWARD_VARIANTS",
    "TIMING_KEYS",
    "Decision",
    "Mission",
    "MissionConfig",
    "MissionResult",
    "add_mission_options",
    "config_from_args",
    "enable_compilation_cache",
    "load_metrics",
    "resolve_world",
    "run_mission",
    "write_json_atomic",
    "write_outputs",
]
