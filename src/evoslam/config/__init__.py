"""Settings as pydantic models with defaults; a TOML file overrides any subset.

Precedence: defaults < ``--config FILE`` < command-line flags. The settings
actually used are written as ``config.toml`` next to every result.

One model per section, in these modules: ``base`` (the checked base model and the TOML
files), ``path`` (log, grid, fitness, chromosome, budget and the path optimisers),
``online`` (the online pipeline's sections and its pose search), ``run``
(:class:`RunConfig`, which holds them all, and the faults), ``schema`` (the loader of
settings earlier versions wrote, through the migrations of ``legacy``).
"""

from evoslam.config.base import (
    FLOAT_LIMIT,
    deep_update,
    describe,
    load_config,
    read_toml,
    to_toml_dict,
)
from evoslam.config.online import (
    UNJUDGED,
    BackendConfig,
    FinalConfig,
    FrontConfig,
    LoopConfig,
    MatchConfig,
    MotionConfig,
    OnlineConfig,
    PoseSearchConfig,
    ScanConfig,
    SmoothConfig,
    SubmapConfig,
)
from evoslam.config.path import (
    BudgetConfig,
    ChromosomeConfig,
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
from evoslam.config.run import FaultConfig, RunConfig

__all__ = [
    "FLOAT_LIMIT",
    "UNJUDGED",
    "BackendConfig",
    "BudgetConfig",
    "ChromosomeConfig",
    "DEConfig",
    "ESConfig",
    "FaultConfig",
    "FinalConfig",
    "FitnessConfig",
    "FrontConfig",
    "GAConfig",
    "GridConfig",
    "HOMConfig",
    "LBGAOMConfig",
    "LineConfig",
    "LogConfig",
    "LoopConfig",
    "MatchConfig",
    "MotionConfig",
    "OnlineConfig",
    "PFConfig",
    "PoseSearchConfig",
    "RMHCConfig",
    "RunConfig",
    "ScanConfig",
    "SmoothConfig",
    "SubmapConfig",
    "deep_update",
    "describe",
    "load_config",
    "read_toml",
    "to_toml_dict",
]
