"""The files of a results folder: the map (PGM + YAML, PNG), the trajectory (TUM), the
corrected log (CARMEN), the history and convergence plot of a path search, metrics.json
and the config.toml that reproduces the run."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from evoslam import geometry
from evoslam.config import RunConfig, to_toml_dict
from evoslam.config.methods import fitness_name
from evoslam.io.carmen_writer import write_carmen
from evoslam.io.mapfile import write_map
from evoslam.io.trajectory import write_tum
from evoslam.limits import give_back
from evoslam.log import Log
from evoslam.results import write_json, write_toml
from evoslam.run.steps import RunOutput
from evoslam.run.truth import Truth, truth_alignment

Array = NDArray[np.float64]


def write_results(
    folder: Path, log: Log, out: RunOutput, cfg: RunConfig, truth: Truth | None = None
) -> None:
    """Write every file of the results folder into ``folder``."""
    from evoslam.plots import plot_convergence, plot_maps  # drawing stays out of the maths

    write_map(folder / "map.yaml", out.image)
    write_tum(folder / "trajectory.tum", log.times, out.poses)
    write_carmen(
        folder / "corrected.clf",
        log,
        out.poses,
        header=f"corrected by evoslam --method {cfg.method} from {log.source}",
    )
    name = Path(log.source).name
    panels = [(f"{name}: {cfg.method}", out.image, _paths(log, out.poses, cfg.method, truth))]
    if out.raw_image is not None:
        panels.insert(
            0, (f"{name}: raw odometry", out.raw_image, _paths(log, log.odom, "odometry", truth))
        )
    give_back()  # the drawing's buffers on a heap without the run's holes
    plot_maps(folder / "map.png", panels)
    if out.history:
        write_history(folder / "history.csv", out.history)
        plot_convergence(
            folder / "convergence.png",
            out.history,
            title=f"{name} — {cfg.method}, {fitness_name(cfg)}",
        )
    write_json(folder / "metrics.json", out.metrics.to_dict())
    write_toml(folder / "config.toml", to_toml_dict(cfg))


def _paths(log: Log, poses: Array, label: str, truth: Truth | None) -> list[tuple[str, Array, str]]:
    """The estimate and, when known, the truth carried into the estimate's frame."""
    paths = [(f"estimate ({label})", poses, "tab:red")]
    if truth is not None and truth.trajectory is not None:
        align = truth_alignment(log.times, poses, truth.trajectory)
        paths.insert(
            0,
            (
                "ground truth",
                geometry.compose(geometry.inverse(align), truth.trajectory.poses),
                "tab:green",
            ),
        )
    return paths


def write_history(path: Path, history: list[dict[str, Any]]) -> None:
    """Per-generation history as CSV (columns from the first row)."""
    cols = list(history[0])
    lines = [",".join(cols)] + [
        ",".join(f"{h[c]:.10g}" if isinstance(h[c], float) else str(h[c]) for c in cols)
        for h in history
    ]
    path.write_text("\n".join(lines) + "\n")
