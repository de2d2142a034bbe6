"""The settings' base model (checked numbers, no unknown keys) and their files:
TOML in, defaults < file < flags, TOML out."""

from __future__ import annotations

import math
import tomllib
import typing
import warnings
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, ValidationError, model_validator

from evoslam.config.schema import current_name, upgrade
from evoslam.errors import ConfigError, InputError, InputWarning
from evoslam.io.files import is_number, read_text

FLOAT_LIMIT = 1e9


def _number_kinds(annotation: Any) -> set[type]:
    """The number types (int, float) a setting's annotation admits, tuples' elements
    included; empty for booleans, strings, literals and sections."""
    if annotation in (int, float):
        return {annotation}
    if typing.get_origin(annotation) is Literal:
        return set()
    out: set[type] = set()
    for arg in typing.get_args(annotation):
        out |= _number_kinds(arg)
    return out


def _words(annotation: Any) -> set[Any]:
    """The literal values (e.g. "auto") a number setting's annotation also admits."""
    if typing.get_origin(annotation) is Literal:
        return set(typing.get_args(annotation))
    out: set[Any] = set()
    for arg in typing.get_args(annotation):
        out |= _words(arg)
    return out


class _Model(BaseModel):
    # no setting is infinite or NaN: a limit that is never reached is not a setting, and
    # config.toml (TOML has no inf in every reader) must hold every setting of a run
    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False)

    @model_validator(mode="before")
    @classmethod
    def _plausible_numbers(cls, data: Any) -> Any:
        """``true`` is not a number (pydantic would read it as 1 in a number setting), and no
        real-valued setting — lengths, angles, times, weights, probabilities — lies beyond
        ``FLOAT_LIMIT`` or, unless 0, below ``1 / FLOAT_LIMIT`` in magnitude (1e300 or 1e-300
        overflow the arithmetic that uses them)."""
        if not isinstance(data, dict):
            return data
        for key, value in data.items():
            f = cls.model_fields.get(key)
            if f is None:
                continue
            kinds = _number_kinds(f.annotation)
            if not kinds:
                continue
            words = _words(f.annotation)
            also = "".join(f" or {w!r}" for w in sorted(words, key=str))
            for v in value if isinstance(value, list | tuple) else [value]:
                if isinstance(v, bool):
                    raise ValueError(f"{key}: {str(v).lower()} is not a number{also}")
                if isinstance(v, str) and v in words:
                    continue
                if isinstance(v, str):  # e.g. from --set: only what a log would write
                    if not is_number(v.strip()):
                        raise ValueError(f"{key}: {v!r} is not a number{also}")
                    v = float(v)
                if not isinstance(v, int | float):
                    continue
                try:
                    fv = float(v)
                except OverflowError:
                    raise ValueError(
                        f"{key}: a number of {len(str(v))} digits is out of range"
                    ) from None
                if (
                    float in kinds
                    and math.isfinite(fv)
                    and (abs(fv) > FLOAT_LIMIT or 0 < abs(fv) < 1 / FLOAT_LIMIT)
                ):
                    raise ValueError(
                        f"{key}: {fv:g} is outside the plausible range "
                        f"[{1 / FLOAT_LIMIT:g}, {FLOAT_LIMIT:g}] in magnitude"
                    )
        return data


def flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested tables as one table of dotted keys (``{"ga": {"q": 3}}`` → ``{"ga.q": 3}``)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out


def deep_update(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = (
            deep_update(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
        )
    return out


def read_toml(path: str | Path) -> dict[str, Any]:
    """A TOML file as a dict; a missing or malformed file is a ConfigError naming it."""
    p = Path(path)
    try:
        text = read_text(p, "TOML file")
    except InputError as exc:
        raise ConfigError(str(exc)) from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML ({exc})") from None


def describe(exc: ValidationError) -> str:
    """A pydantic error as ``key: message; ...`` with dotted keys."""
    return "; ".join(
        f"{'.'.join(str(x) for x in e['loc']) or 'settings'}: "
        f"{e['msg'].removeprefix('Value error, ')}"
        for e in exc.errors()
    )


def load_config(
    model: type[_Model], path: str | Path | None = None, overrides: dict[str, Any] | None = None
) -> Any:
    """Build ``model`` from defaults, a TOML file and a dict of overrides (None values dropped)."""
    data = read_toml(path) if path is not None else {}
    over = drop_none(overrides or {})
    if "schema_version" in model.model_fields:  # settings an earlier version wrote, too
        data, over = _upgraded(data, f"{path}: "), _upgraded(over, "settings: ")
    data = deep_update(data, over)  # the flags win over the file
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        where = f"{path}: " if path else ""
        raise ConfigError(f"{where}invalid setting: {describe(exc)}") from None


def _upgraded(data: dict[str, Any], where: str) -> dict[str, Any]:
    """``data`` with the settings of an earlier version read at their new place, saying so
    (a results folder of an earlier version re-runs)."""
    data, old = upgrade(data, where)
    if old:
        shown = ", ".join(f"{k} is now {current_name(k)}" for k in old[:3])
        more = f" and {len(old) - 3} more (docs/usage.md)" if len(old) > 3 else ""
        warnings.warn(
            InputWarning(
                f"{where}{len(old)} renamed settings read at their new place: {shown}{more}"
            ),
            stacklevel=3,
        )
    return data


def drop_none(d: dict[str, Any]) -> dict[str, Any]:
    return {k: drop_none(v) if isinstance(v, dict) else v for k, v in d.items() if v is not None}


def to_toml_dict(cfg: BaseModel) -> dict[str, Any]:
    """The settings as a TOML-writable dict (TOML has no null: unset values are left out)."""
    return cfg.model_dump(mode="json", exclude_none=True)
