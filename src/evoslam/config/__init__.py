"""Settings as pydantic models with defaults; a TOML file overrides any subset.

Precedence: defaults < ``--config FILE`` < command-line flags. The settings
actually used are written as ``config.toml`` next to every result.

One model per section, in four modules: ``base`` (the checked base model and the TOML
files), ``path`` (log, grid, fitness and the path optimisers), ``online`` (the online
pipeline and its pose search), ``run`` (:class:`RunConfig`, which holds them all, and the
faults).
"""

from evoslam.config.base import (
    FLOAT_LIMIT,
    deep_update,
    describe,
    load_config,
    read_toml,
    to_toml_dict,
)
from evoslam.config.online import UNJUDGED, OnlineConfig, PoseSearchConfig
from evoslam.config.path import (
    DEConfig,
    ESConfig,
    FitnessConfig,
    GAConfig,
    GridConfig,
    HOMConfig,
    LBGAOMConfig,
    LineConfig,
    LogConfig,
    PFConfig,
    RMHCConfig,
)
from evoslam.config.run import (
    LBGAOM_EVALUATIONS,
    LBGAOM_POPULATION,
    FaultConfig,
    RunConfig,
    reads,
    unused_settings,
    used_sections,
)

__all__ = [
    "FLOAT_LIMIT",
    "LBGAOM_EVALUATIONS",
    "LBGAOM_POPULATION",
    "UNJUDGED",
    "DEConfig",
    "ESConfig",
    "FaultConfig",
    "FitnessConfig",
    "GAConfig",
    "GridConfig",
    "HOMConfig",
    "LBGAOMConfig",
    "LineConfig",
    "LogConfig",
    "OnlineConfig",
    "PFConfig",
    "PoseSearchConfig",
    "RMHCConfig",
    "RunConfig",
    "deep_update",
    "describe",
    "load_config",
    "read_toml",
    "reads",
    "to_toml_dict",
    "unused_settings",
    "used_sections",
]
