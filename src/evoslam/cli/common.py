"""What every command shares: the app, the consoles, the log options, a spinner."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.progress import Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

from evoslam.errors import ConfigError

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
    help="2D laser SLAM by evolutionary optimisation.",
)
out_console = Console()
err_console = Console(stderr=True)


def _log_path(path: Path) -> Path:
    """A standard log's name (``evoslam data list``) as its cached file; paths unchanged."""
    from evoslam.datasets import resolve_log

    return resolve_log(path)


LogOpt = Annotated[
    Path,
    typer.Argument(
        help="CARMEN log (.clf, .gz), ROS bag (.bag, ROS 2 folder) or a standard log's name "
        "(evoslam data list)",
        show_default=False,
        callback=_log_path,
    ),
]
BeamsOpt = Annotated[
    str | None, typer.Option(help="FLASER beam angles: carmen (start at -90°) or centered")
]
LaserOpt = Annotated[str | None, typer.Option(help="CARMEN laser message to use, e.g. FLASER")]
MaxRangeOpt = Annotated[
    float | None, typer.Option(help="Maximum range [m] (no-return readings); default from the log")
]
ScanTopicOpt = Annotated[str | None, typer.Option(help="ROS bag LaserScan topic")]
OdomTopicOpt = Annotated[str | None, typer.Option(help="ROS bag Odometry topic")]


@contextmanager
def stage(text: str) -> Iterator[None]:
    """A spinner with elapsed time on stderr while a step runs (none when not a terminal)."""
    if not err_console.is_terminal:
        yield
        return
    with Progress(
        SpinnerColumn(),
        TextColumn("{task.description}"),
        TimeElapsedColumn(),
        console=err_console,
        transient=True,
    ) as prog:
        prog.add_task(text, total=None)
        yield


def log_options(
    beams: str | None,
    laser: str | None,
    max_range: float | None,
    scan_topic: str | None,
    odom_topic: str | None,
) -> dict[str, Any]:
    if beams is not None and beams not in ("carmen", "centered"):
        raise ConfigError(f"--beams must be 'carmen' or 'centered', not {beams!r}")
    if max_range is not None and not max_range > 0:
        raise ConfigError(f"--max-range must be positive, not {max_range}")
    return {
        "beams": beams,
        "laser": laser,
        "max_range": max_range,
        "scan_topic": scan_topic,
        "odom_topic": odom_topic,
    }


def read_input(path: Path, opts: dict[str, Any]):
    from evoslam.io import read_log

    with stage(f"reading {path}"):
        return read_log(path, **opts)
