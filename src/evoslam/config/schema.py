"""The loader of settings written by earlier versions: the one door to their names.

Settings are written with the version of their layout (``schema_version`` in a config
file, a results folder's ``config.toml`` and a stored experiment run; none written: 1, the
flat ``[online]`` layout before its sections). :func:`upgrade` applies the migrations after
that version, in order, and marks the settings with the version they now have, so they
are migrated once however often they are validated. The migrations' tables live in
:mod:`evoslam.config.legacy`, which nothing else imports; an experiment's keys given under
a setting's old name, and a test's identity (which keeps the name a setting was first
released under, so a test keeps its seeds across a move), are asked of this module.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from evoslam.config import legacy
from evoslam.errors import ConfigError

SCHEMA_VERSION = 2
"""The settings' layout this version writes."""

Migration = Callable[[dict[str, Any], str], tuple[dict[str, Any], list[str]]]

MIGRATIONS: tuple[tuple[int, Migration], ...] = (
    (2, legacy.migrate),  # the flat [online] keys into its sections; [ga]'s genes and budget out
)
"""The migrations, in order: the version each brings settings to, and the step, which
returns the settings and the old keys it moved."""


def version(data: dict[str, Any], where: str = "") -> int:
    """The layout version ``data`` was written in (1 when it does not say)."""
    v = data.get("schema_version", 1)
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        raise ConfigError(f"{where}schema_version must be a whole number ≥ 1, not {v!r}")
    if v > SCHEMA_VERSION:
        raise ConfigError(
            f"{where}schema_version {v}: written by a newer evoslam (this one reads settings "
            f"up to schema_version {SCHEMA_VERSION}); upgrade evoslam to read them"
        )
    return v


def upgrade(data: dict[str, Any], where: str = "") -> tuple[dict[str, Any], list[str]]:
    """``data`` (a whole run's settings as nested tables) at :data:`SCHEMA_VERSION`, and the
    old keys the migrations moved; data already at it is returned as it is (``where``
    names the file in errors)."""
    v = version(data, where)
    if v == SCHEMA_VERSION:
        return data, []
    moved: list[str] = []
    for to, step in MIGRATIONS:
        if to > v:
            data, found = step(data, where)
            moved += found
    return {**data, "schema_version": SCHEMA_VERSION}, moved


def current_name(key: str) -> str:
    """A setting's name now (``section.name``), given its name in any earlier version
    (through every rename, should it have moved more than once)."""
    seen = {key}
    while (key := legacy.RENAMED.get(key, key)) not in seen:
        seen.add(key)
    return key


def moved_to(key: str) -> str | None:
    """Where the old setting ``key`` lives now; None when it did not move."""
    return current_name(key) if key in legacy.RENAMED else None


def first_name(key: str) -> str:
    """The name a setting was first released under: a test's identity keeps it, so a test
    keeps its seeds when the setting moves."""
    return legacy.LEGACY_NAME.get(key, key)


def former_default(key: str, value: Any) -> bool:
    """Is ``value`` the default an earlier version wrote for the setting ``key``? A results
    folder's own config.toml holds it where its run did not read the setting."""
    return value in legacy.FORMER_DEFAULTS.get(key, ())
