"""A whole log localised on a map (what ``evoslam localize`` runs), and its results folder:
``trajectory.tum``, ``metrics.json``, ``localize.png`` and the ``config.toml`` that
reproduces it."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from evoslam.config.base import to_toml_dict
from evoslam.config.localize import LocalizeConfig
from evoslam.errors import InputError
from evoslam.io.mapfile import MapImage
from evoslam.io.trajectory import write_tum
from evoslam.localize.localizer import GLOBAL, Localizer
from evoslam.log import Log
from evoslam.online.mapper import Laser
from evoslam.results import write_json, write_toml

Array = NDArray[np.float64]


def aligned(times: Array, poses: Array, want: Array, path: str | Path) -> Array:
    """A reference trajectory's pose at each of a log's scan times (the nearest, within
    1 ms), or an InputError naming ``path`` and the first scan without one."""
    order = np.argsort(times, kind="stable")
    times, poses = times[order], poses[order]
    k = np.clip(np.searchsorted(times, want), 0, len(times) - 1)
    k1 = np.clip(k - 1, 0, len(times) - 1)
    k = np.where(np.abs(times[k1] - want) < np.abs(times[k] - want), k1, k)
    off = np.abs(times[k] - want)
    if len(off) and off.max() > 1e-3:
        i = int(np.argmax(off))
        raise InputError(
            f"no pose within 1 ms of the log's scan {i} (t = {want[i]:.3f} s); expected the "
            "trajectory of this log's scans (e.g. its mapping run's trajectory.tum)",
            path,
        )
    return poses[k]


def localize_log(
    log: Log,
    map: MapImage | str | Path,
    cfg: LocalizeConfig,
    initial: Any = None,
    scans: range | None = None,
    odometry: Array | None = None,
) -> tuple[Localizer, float]:
    """Feed ``scans`` of ``log`` (all by default) to a :class:`Localizer` on ``map``;
    ``odometry`` (N, 3) replaces the log's (a kidnapping is a jump in it). Returns the
    localiser and the seconds it took."""
    loc = Localizer(map, cfg, Laser.of(log), initial, name=log.source)
    odom = log.odom if odometry is None else odometry
    own = log.per_scan_geometry
    t0 = time.perf_counter()
    for i in scans if scans is not None else range(len(log)):
        if own:  # a scan's own beams, without the padding of a table of them
            a = log.scan_angles(i)
            keep = ~np.isnan(a)
            loc.add(log.times[i], log.ranges[i][keep], odom[i], a[keep])
        else:
            loc.add(log.times[i], log.ranges[i], odom[i])
    return loc, time.perf_counter() - t0


def write_localize(
    folder: Path,
    loc: Localizer,
    image: MapImage,
    seconds: float,
    sources: dict[str, str],
    reference: Array | None = None,
    against: dict[str, Any] | None = None,
) -> None:
    """Every file of ``evoslam localize``'s results folder, into ``folder``."""
    from evoslam.plots import plot_localization

    tr = loc.trajectory
    times = np.array(loc.trace.times)
    ok = np.isfinite(tr).all(axis=1)
    write_tum(folder / "trajectory.tum", times[ok], tr[ok])
    m = loc.metrics()
    span = float(times[-1] - times[0]) if len(times) > 1 else 0.0
    m["seconds"] = round(seconds, 3)
    m["log_seconds"] = round(span, 3)
    m["speed_vs_log"] = round(span / seconds, 1) if seconds > 0 else None
    if against is not None:
        m["reference"] = against
    write_json(folder / "metrics.json", {**sources, "localize": m})
    states = np.array(loc.trace.states)
    plot_localization(
        folder / "localize.png",
        image,
        tr,
        states == GLOBAL,
        [k for k, e in loc.trace.events if e in ("lost", "relocalised")],
        reference,
        title=f"{Path(sources.get('log', 'log')).name} on {Path(sources.get('map', 'map')).name}"
        f" — {loc.config.method}",
    )
    write_toml(folder / "config.toml", {"localize": to_toml_dict(loc.config)})
