"""``evoslam convert`` and ``evoslam lines``: log formats, and one scan's lines."""

from __future__ import annotations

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
    log_options,
    out_console,
    read_input,
    stage,
)
from evoslam.errors import ConfigError


def convert(
    log: LogOpt,
    out: Annotated[
        Path,
        typer.Argument(
            help="Output: .clf (CARMEN), .bag (ROS 1) or a folder "
            "name ending in _ros2 / with --ros2 (ROS 2)",
            show_default=False,
        ),
    ],
    ros2: Annotated[bool, typer.Option("--ros2", help="Write a ROS 2 bag folder")] = False,
    beams: BeamsOpt = None,
    laser: LaserOpt = None,
    max_range: MaxRangeOpt = None,
    scan_topic: ScanTopicOpt = None,
    odom_topic: OdomTopicOpt = None,
) -> None:
    """Convert a log between CARMEN and ROS 1/2 bags (LaserScan + Odometry)."""
    from evoslam.io.carmen_writer import write_carmen
    from evoslam.io.rosbag_writer import write_bag

    lg = read_input(log, log_options(beams, laser, max_range, scan_topic, odom_topic))
    with stage(f"writing {out}"):
        if ros2 or out.name.endswith("_ros2"):
            write_bag(lg, out, version=2)
        elif out.suffix == ".bag":
            write_bag(lg, out, version=1)
        elif out.suffix in (".clf", ".log", ".txt"):
            write_carmen(out, lg, odometry=True, header=f"converted by evoslam from {log}")
        else:
            raise ConfigError(f"{out}: cannot tell the output format; use .clf, .bag or --ros2")
    out_console.print(f"wrote {out}: {len(lg)} scans of {lg.n_beams} beams")


def lines(
    log: LogOpt,
    scan: Annotated[int, typer.Option(help="Scan index (0-based)")] = 0,
    out: Annotated[Path, typer.Option(help="Output picture (PNG)")] = Path("lines.png"),
    beams: BeamsOpt = None,
    laser: LaserOpt = None,
    max_range: MaxRangeOpt = None,
    scan_topic: ScanTopicOpt = None,
    odom_topic: OdomTopicOpt = None,
) -> None:
    """Draw one scan with the lines split-and-merge extracts from it (thesis figure 6.4)."""

    from evoslam import beams as beam_geometry
    from evoslam.lines import LineConfig, extract_lines
    from evoslam.plots import plot_scan_lines

    lg = read_input(log, log_options(beams, laser, max_range, scan_topic, odom_topic))
    if not 0 <= scan < len(lg):
        raise ConfigError(f"--scan {scan} is outside the log's {len(lg)} scans (0..{len(lg) - 1})")
    sub = lg.subset(np.array([scan]))
    segs = extract_lines(sub, LineConfig()).table
    r, a = sub.ranges[0], sub.scan_angles(0)
    ok = (r > 0) & (r < sub.max_range)
    pts = beam_geometry.ends(0.0, 0.0, a[ok], r[ok])  # in the laser's frame, as the lines are
    plot_scan_lines(out, pts, segs, title=f"{log.name}, scan {scan}: split-and-merge")
    t = Table(title=f"{log.name} scan {scan}: {len(segs)} lines from {len(pts)} points")
    for c in ("line", "x1", "y1", "x2", "y2", "length", "r", "α [deg]", "points", "rms [m]"):
        t.add_column(c)
    for i, s in enumerate(segs):
        length = float(np.hypot(s[3] - s[1], s[4] - s[2]))
        t.add_row(
            str(i),
            *(f"{v:.3f}" for v in s[1:5]),
            f"{length:.3f}",
            f"{s[5]:.3f}",
            f"{np.degrees(s[6]):.1f}",
            f"{int(s[7])}",
            f"{s[8]:.4f}",
        )
    out_console.print(t)
    out_console.print(f"picture: {out}")
