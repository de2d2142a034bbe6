"""Settings as pydantic models with defaults; a TOML file overrides any subset.

Precedence: defaults < ``--config FILE`` < command-line flags. The settings
actually used are written as ``config.toml`` next to every result.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from evoslam.errors import ConfigError


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class LogConfig(_Model):
    """How a log is read."""

    beams: Literal["carmen", "centered"] = "carmen"
    """FLASER beam-angle convention (see evoslam.io.carmen)."""
    laser: str | None = None
    """CARMEN laser message type to use (default: first of ROBOTLASER1, FLASER, RAWLASER1, ...)."""
    max_range: float | None = Field(default=None, gt=0)
    """Override the log's (or inferred) maximum range [m]."""
    scan_topic: str | None = None
    odom_topic: str | None = None


class GridConfig(_Model):
    """Occupancy grid rendering."""

    resolution: float = Field(default=0.05, gt=0)
    beam_stride: int = Field(default=1, ge=1)
    """Use every k-th beam."""
    free_range: float = Field(default=8.0, gt=0)
    """No-return readings mark free space up to this range only [m]."""
    hit_range: float | None = Field(default=None, gt=0)
    """Ignore returns farther than this [m] (None: use all)."""
    l_occ: float = 0.85
    """Log-odds added per hit."""
    l_free: float = -0.4
    """Log-odds added per miss."""
    margin: float = Field(default=1.0, ge=0)
    """Border around the data [m]."""


class RunConfig(_Model):
    """Everything ``evoslam run`` uses."""

    method: Literal["odometry"] = "odometry"
    pipeline: Literal["path"] = "path"
    seed: int = 1
    log: LogConfig = LogConfig()
    grid: GridConfig = GridConfig()


def deep_update(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = deep_update(out[k], v) if isinstance(v, dict) and isinstance(out.get(k),
                                                                              dict) else v
    return out


def load_config(model: type[_Model], path: str | Path | None = None,
                overrides: dict[str, Any] | None = None) -> Any:
    """Build ``model`` from defaults, a TOML file and a dict of overrides (None values dropped)."""
    data: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        try:
            data = tomllib.loads(p.read_text())
        except FileNotFoundError:
            raise ConfigError(f"{p}: file not found") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{p}: not valid TOML ({exc})") from None
    data = deep_update(data, _drop_none(overrides or {}))
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        where = f"{path}: " if path else ""
        msgs = "; ".join(f"{'.'.join(str(x) for x in e['loc'])}: {e['msg']}"
                         for e in exc.errors())
        raise ConfigError(f"{where}invalid setting: {msgs}") from None


def _drop_none(d: dict[str, Any]) -> dict[str, Any]:
    return {k: _drop_none(v) if isinstance(v, dict) else v for k, v in d.items()
            if v is not None}


def to_toml_dict(cfg: BaseModel) -> dict[str, Any]:
    """The settings as a TOML-writable dict (TOML has no null: unset values are left out)."""
    return cfg.model_dump(mode="json", exclude_none=True)
