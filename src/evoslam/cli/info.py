"""``evoslam info``: what a log holds."""

from __future__ import annotations

import json
import math
from typing import Annotated, Any

import numpy as np
import typer
from rich.markup import escape
from rich.table import Table

from evoslam.cli.common import (
    BeamsOpt,
    LaserOpt,
    LogOpt,
    MaxRangeOpt,
    OdomTopicOpt,
    ScanTopicOpt,
    log_options,
    out_console,
    read_input,
)


def info(
    log: LogOpt,
    beams: BeamsOpt = None,
    laser: LaserOpt = None,
    max_range: MaxRangeOpt = None,
    scan_topic: ScanTopicOpt = None,
    odom_topic: OdomTopicOpt = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object")] = False,
) -> None:
    """Summarise a log: scans, beams, field of view, max range, duration, odometry path."""
    lg = read_input(log, log_options(beams, laser, max_range, scan_topic, odom_topic))
    valid = lg.valid_mask()
    # over every scan's own angles (NaN pads the short scans of a per-scan log)
    has_angles = lg.n_beams > 0 and not np.all(np.isnan(lg.angles))
    data = {
        "file": str(log),
        "scans": len(lg),
        "beams": lg.n_beams,
        "fov_deg": math.degrees(lg.field_of_view),
        "angle_min_deg": math.degrees(float(np.nanmin(lg.angles))) if has_angles else None,
        "angle_max_deg": math.degrees(float(np.nanmax(lg.angles))) if has_angles else None,
        "max_range_m": lg.max_range if math.isfinite(lg.max_range) else None,
        "per_scan_geometry": lg.per_scan_geometry,
        "valid_readings": _valid_share(lg, valid),
        "duration_s": lg.duration,
        "start_time": float(lg.times[0]),
        "odometry_samples": len(lg.odometry),
        "odometry_length_m": lg.odometry_length,
        "notes": lg.notes,
        "time_backwards": int(lg.backwards.size),
    }
    if as_json:
        out_console.print_json(json.dumps(data))
        return
    t = Table(title=str(log), show_header=False)
    t.add_row("scans", f"{data['scans']}")
    t.add_row("beams", f"{data['beams']}")
    fov = data["fov_deg"]
    span = f" ({data['angle_min_deg']:.1f}° … {data['angle_max_deg']:.1f}°)" if has_angles else ""
    t.add_row("field of view", f"{fov:.1f}°{span}")
    mr = data["max_range_m"]
    t.add_row("max range", "none (no pile of no-returns)" if mr is None else f"{mr:g} m")
    t.add_row("valid readings", f"{100 * data['valid_readings']:.1f} %")
    t.add_row("duration", f"{data['duration_s']:.1f} s")
    t.add_row(
        "odometry", f"{data['odometry_samples']} samples, {data['odometry_length_m']:.1f} m path"
    )
    if data["time_backwards"]:
        t.add_row(
            "time order",
            f"[red]{data['time_backwards']} scans stamped before an "
            "earlier one[/red] (the online pipeline skips them, the path "
            "pipeline's optimisers refuse the log, eval pairs by time)",
        )
    for n in lg.notes:
        t.add_row("note", escape(n))
    out_console.print(t)


def _valid_share(lg: Any, valid: np.ndarray) -> float:
    """Share of the readings that are returns (a per-scan log's padding is no reading)."""
    if not lg.per_scan_geometry:
        return float(valid.mean()) if valid.size else 0.0
    total = int(lg.beam_counts().sum())
    return float(valid.sum()) / total if total else 0.0
