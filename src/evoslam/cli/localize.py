"""``evoslam localize``: a log localised on a saved map (global, tracking, recovery)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated

import numpy as np
import typer
from rich.table import Table

from evoslam.cli.common import (
    BeamsOpt,
    LaserOpt,
    LogOpt,
    MaxRangeOpt,
    OdomTopicOpt,
    ScanTopicOpt,
    err_console,
    log_options,
    out_console,
    read_input,
    stage,
)
from evoslam.errors import ConfigError


def _pose(text: str | None) -> list[float] | None:
    if text is None:
        return None
    from evoslam.io.files import is_number

    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 3 or not all(is_number(p) for p in parts):
        raise ConfigError(f"--initial is {text!r}, expected x,y,θ (metres, metres, radians)")
    v = [float(p) for p in parts]
    if not all(math.isfinite(x) for x in v):
        raise ConfigError(f"--initial is {text!r}, expected finite numbers")
    return v


def localize(
    map: Annotated[
        Path, typer.Argument(help="The map: map_server YAML (and its PGM)", show_default=False)
    ],
    log: LogOpt,
    initial: Annotated[
        str | None,
        typer.Option(help="Start pose x,y,θ on the map [m, m, rad]; default: a global search"),
    ] = None,
    method: Annotated[
        str | None, typer.Option(help="Global search: hom (default, the thesis' hybrid) or mcl")
    ] = None,
    seed: Annotated[int | None, typer.Option(help="Random seed (default 1)")] = None,
    config: Annotated[
        Path | None, typer.Option(help="TOML settings file (its [localize] table)")
    ] = None,
    reference: Annotated[
        Path | None,
        typer.Option(
            help="A TUM trajectory of the same scans on this map (e.g. the mapping run's "
            "trajectory.tum): errors against it in metrics.json and the picture"
        ),
    ] = None,
    out: Annotated[
        Path | None,
        typer.Option(help="Results folder [default: results/<UTC time>/, results/latest]"),
    ] = None,
    beams: BeamsOpt = None,
    laser: LaserOpt = None,
    max_range: MaxRangeOpt = None,
    scan_topic: ScanTopicOpt = None,
    odom_topic: OdomTopicOpt = None,
) -> None:
    """Localise a log on a saved map: a global search when no initial pose is given, then
    tracking, and the global search again when the scans stop agreeing with the map."""
    from evoslam.io.mapfile import read_map
    from evoslam.io.trajectory import read_tum
    from evoslam.localize import localize_settings
    from evoslam.localize.field import map_field
    from evoslam.localize.run import aligned, localize_log, write_localize
    from evoslam.results import results_folder

    start = _pose(initial)
    cfg = localize_settings(config, {"method": method, "seed": seed})
    with stage(f"reading {map}"):
        image = read_map(map)
        map_field(image, cfg.field, str(map))  # not a usable map: said before the log is read
    lg = read_input(log, log_options(beams, laser, max_range, scan_topic, odom_topic))
    ref = None
    if reference is not None:
        tr = read_tum(reference)
        ref = aligned(tr.times, tr.poses, lg.times, reference)
    inputs = [p for p in (map, log, reference, config) if p is not None]
    with results_folder(out, inputs=inputs) as folder:
        with stage(f"localising {len(lg)} scans on {map}"):
            loc, seconds = localize_log(lg, image, cfg, start)
        m = loc.metrics()
        with stage("writing results"):
            write_localize(
                folder,
                loc,
                image,
                seconds,
                {"map": str(map), "log": str(log)},
                ref,
                _against(loc.trajectory, ref, loc) if ref is not None else None,
            )
    _summary(m, seconds, float(lg.times[-1] - lg.times[0]) if len(lg) > 1 else 0.0)
    if not m["converged"] and start is None:
        err_console.print(
            "warning: the pose was never found on the map (is it the map of this log's "
            "building?); trajectory.tum holds the global search's best guesses"
        )
    out_console.print(f"results: {out if out is not None else Path('results/latest').resolve()}")


def _against(est: np.ndarray, ref: np.ndarray, loc) -> dict[str, object]:
    """Position and heading errors against the reference, from the first convergence on."""
    first = next((k for k, e in loc.trace.events if e == "converged"), None)
    if loc.trace.states and loc.trace.states[0] == "tracking":
        first = 0  # tracking from an initial pose
    if first is None:
        return {"after_convergence": None}
    d = np.hypot(*(est[first:, :2] - ref[first:, :2]).T)
    h = np.degrees(np.abs((est[first:, 2] - ref[first:, 2] + np.pi) % (2 * np.pi) - np.pi))
    return {
        "after_convergence": {
            "position_mean_m": round(float(np.nanmean(d)), 4),
            "position_max_m": round(float(np.nanmax(d)), 4),
            "heading_mean_deg": round(float(np.nanmean(h)), 3),
            "within_0.3m_5deg": round(float(np.mean((d < 0.3) & (h < 5))), 4),
        }
    }


def _summary(m: dict, seconds: float, span: float) -> None:
    t = Table(title=f"localisation ({m['method']})")
    t.add_column("")
    t.add_column("value", justify="right")
    fc = m["first_convergence"]
    rows = [
        ("scans", f"{m['scans']}"),
        (
            "first convergence",
            "never" if fc is None else f"scan {fc['scan']}, {fc['seconds']:.1f} s of the log",
        ),
        ("losses / recoveries", f"{m['losses']} / {m['recoveries']}"),
        ("evaluations", f"{m['evaluations']:,}"),
        ("mean score", "–" if m["score_mean"] is None else f"{m['score_mean']:.3f}"),
        ("time", f"{seconds:.1f} s ({span / seconds:.0f}× the log's pace)" if seconds else "–"),
    ]
    for k, v in rows:
        t.add_row(k, v)
    out_console.print(t)
