"""The migration to the settings' layout 2 (:mod:`evoslam.config.schema` applies it, and
nothing else imports this module): the flat ``[online]`` keys of layout 1 (``loop_every``,
``final_rounds``, ...) live in the online pipeline's sections (``[online.loop] every``,
``[online.final] rounds``), and the chromosome and budget left ``[ga]``. A config file, a
results folder's ``config.toml`` or a stored experiment run written before still loads:
:func:`migrate` moves each old key to its new place (docs/decisions.md)."""

from __future__ import annotations

from typing import Any

from evoslam.errors import ConfigError

_ONLINE: dict[str, tuple[str, tuple[tuple[str, str], ...]]] = {
    "motion": (
        "",
        (
            ("min_travel", "min_travel"),
            ("min_turn", "min_turn"),
            ("max_interval", "max_interval"),
            ("odom_noise", "odom_noise"),
            ("max_jump", "max_jump"),
        ),
    ),
    "scan": (
        "",
        (
            ("scan_min_range", "min_range"),
            ("scan_max_range", "max_range"),
            ("max_points", "max_points"),
        ),
    ),
    "submap": (
        "",
        (
            ("submap_scans", "scans"),
            ("submap_size", "size"),
            ("field_resolution", "resolution"),
            ("field_sigma", "field_sigma"),
            ("field_refresh", "refresh"),
            ("bridge_gap", "bridge_gap"),
            ("bridge_tol", "bridge_tol"),
        ),
    ),
    "front": (
        "front_",
        (
            ("population", "population"),
            ("generations", "generations"),
            ("window", "window"),
            ("observed", "observed"),
            ("check", "check"),
            ("gate", "gate"),
            ("retry_window", "retry_window"),
            ("min_margin", "min_margin"),
            ("min_score", "min_score"),
        ),
    ),
    "match": (
        "match_",
        (
            ("kappa", "kappa"),
            ("sigma", "sigma"),
            ("floor_xy", "floor_xy"),
            ("floor_theta", "floor_theta"),
            ("probe_xy", "probe_xy"),
            ("probe_theta", "probe_theta"),
            ("min_drop", "min_drop"),
            ("distinct", "distinct"),
        ),
    ),
    "loop": (
        "loop_",
        (
            ("every", "every"),
            ("radius", "radius"),
            ("candidates", "candidates"),
            ("window_xy", "window_xy"),
            ("window_theta", "window_theta"),
            ("population", "population"),
            ("generations", "generations"),
            ("retry", "retry"),
            ("points", "points"),
            ("sigma", "field_sigma"),
            ("min_score", "min_score"),
            ("max_free", "max_free"),
            ("history", "history"),
            ("sigma_xy", "sigma_xy"),
            ("sigma_theta", "sigma_theta"),
            ("covariance", "covariance"),
            ("check", "check"),
            ("gate", "gate"),
        ),
    ),
    "backend": (
        "",
        (
            ("odom_sigma_xy", "odom_sigma_xy"),
            ("odom_sigma_theta", "odom_sigma_theta"),
            ("robust", "robust"),
            ("robust_k", "robust_k"),
        ),
    ),
    "final": (
        "final_",
        (
            ("rounds", "rounds"),
            ("sigma", "sigma"),
            ("all", "skipped"),
            ("centroids", "centroids"),
            ("check", "check"),
            ("guess_sigma_xy", "guess_sigma_xy"),
            ("guess_sigma_theta", "guess_sigma_theta"),
            ("prior", "prior"),
        ),
    ),
    "smooth": ("smooth_", (("sigma_xy", "sigma_xy"), ("sigma_theta", "sigma_theta"))),
}

RENAMED: dict[str, str] = {
    # first the old flags named like a new section: a file with both ``smooth = false`` and
    # ``smooth_sigma_xy`` needs the flag moved before the table ``smooth`` is made
    "online.loops": "online.loop.enabled",
    "online.smooth": "online.smooth.enabled",
    **{
        f"online.{prefix}{old}": f"online.{sec}.{new}"
        for sec, (prefix, pairs) in _ONLINE.items()
        for old, new in pairs
    },
    "online.motion_prior": "online.front.motion_prior",
    "online.edge_covariance": "online.front.covariance",
    "online.refine_iterations": "online.match.refine_iterations",
    **{
        f"ga.{k}": f"chromosome.{k}"
        for k in ("segment_length", "bound_distance", "bound_heading", "bound_heading_turn")
    },
    "ga.max_evaluations": "budget.max_evaluations",
}
"""Every setting that moved: old dotted key → new dotted key."""
LEGACY_NAME: dict[str, str] = {new: old for old, new in RENAMED.items()}
"""A moved setting's old name (an experiment's tests keep the identity, and so the seeds,
they had under it)."""


FORMER_DEFAULTS: dict[str, tuple[Any, ...]] = {"online.backend.scan_icp": (0.0,)}
"""Settings whose default changed: dotted key → the defaults earlier versions wrote. A
results folder's own config.toml holds them where its run did not read the setting."""


def migrate(data: dict[str, Any], where: str = "") -> tuple[dict[str, Any], list[str]]:
    """``data`` (a whole run's settings as nested tables) with every old key of
    :data:`RENAMED` moved to its new place, and the old keys it found. A key given under
    both names with different values is an error (``where`` names the file)."""
    found = [k for k in RENAMED if _has(data, k)]
    if not found:
        return data, []
    out = _copy(data)
    for old in found:
        value = _pop(out, old)
        new = RENAMED[old]
        if _has(out, new) and not _same(_get(out, new), value):
            raise ConfigError(
                f"{where}{old} (the old name of {new}) and {new} are both given, with "
                f"different values"
            )
        _set(out, new, value, where)
    return out, found


def _same(a: Any, b: Any) -> bool:
    """Equal, and a flag only equals a flag (``True == 1`` in Python)."""
    return a == b and isinstance(a, bool) == isinstance(b, bool)


def _copy(d: dict[str, Any]) -> dict[str, Any]:
    return {k: _copy(v) if isinstance(v, dict) else v for k, v in d.items()}


def _has(d: dict[str, Any], key: str) -> bool:
    *path, last = key.split(".")
    for p in path:
        d = d.get(p)  # type: ignore[assignment]
        if not isinstance(d, dict):
            return False
    # "online.smooth" was a flag; as a table it is the new section
    return last in d and not (isinstance(d[last], dict) and key in _SECTIONS)


def _get(d: dict[str, Any], key: str) -> Any:
    for p in key.split("."):
        d = d[p]
    return d


def _pop(d: dict[str, Any], key: str) -> Any:
    *path, last = key.split(".")
    for p in path:
        d = d[p]
    return d.pop(last)


def _set(d: dict[str, Any], key: str, value: Any, where: str = "") -> None:
    *path, last = key.split(".")
    for p in path:
        nxt = d.setdefault(p, {})
        if not isinstance(nxt, dict):  # e.g. an old flag under a new section's name
            raise ConfigError(f"{where}{'.'.join(path)} must be a table of settings, not {nxt!r}")
        d = nxt
    d[last] = value


# old keys that are also the name of a new section
_SECTIONS = {"online.smooth"}
