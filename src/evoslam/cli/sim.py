"""``evoslam simulate`` and ``evoslam demo``: the simulator, and the built-in world end to end."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from evoslam.cli.common import (
    out_console,
    stage,
)
from evoslam.cli.run import generation_progress


def simulate(
    world: Annotated[
        str, typer.Option(help="Built-in world name or a floor plan / PGM / PNG file")
    ] = "thesis",
    seed: Annotated[int, typer.Option(help="Random seed", min=0)] = 1,
    out: Annotated[Path | None, typer.Option(help="Output folder")] = None,
    config: Annotated[Path | None, typer.Option(help="TOML simulator settings")] = None,
) -> None:
    """Simulate a robot with odometry and laser in a world (thesis chapter 3)."""
    from evoslam.results import results_folder
    from evoslam.simulate import write_simulation

    inputs = [p for p in (config, Path(world)) if p is not None and Path(p).exists()]
    with results_folder(out, inputs=inputs) as folder, stage(f"simulating {world}"):
        res = write_simulation(folder, world, seed, config)
    final = out if out is not None else Path("results/latest").resolve()
    out_console.print(
        f"simulated {res.log.source}: {len(res.log)} scans, "
        f"{res.log.odometry_length:.1f} m odometry path"
    )
    out_console.print(
        f"written: {final}/ (log.clf, truth.tum, truth_map.pgm, truth_map.yaml, world.png)"
    )


def demo(
    out: Annotated[
        Path | None, typer.Option(help="Output folder [default: results/<UTC time>/]")
    ] = None,
    seed: Annotated[int, typer.Option(help="Random seed", min=0)] = 1,
) -> None:
    """Simulate the thesis world, run the best available method, evaluate it against the truth."""
    from evoslam.config import RunConfig
    from evoslam.results import results_folder
    from evoslam.run.steps import run as run_log
    from evoslam.run.truth import find_truth
    from evoslam.run.write import write_results
    from evoslam.simulate import write_simulation

    t0 = time.perf_counter()
    with results_folder(out) as folder:
        with stage("simulating the thesis world"):
            write_simulation(folder / "world", "thesis", seed, None, make_dir=True)
        from evoslam.io import read_log

        lg = read_log(folder / "world" / "log.clf")
        gt = find_truth(folder / "world" / "log.clf")
        rows = []
        for method in ("odometry", "ga"):
            cfg = RunConfig(pipeline="path", method=method, seed=seed)
            with generation_progress(cfg) as progress:
                res = run_log(lg, cfg, gt, progress)
                (folder / method).mkdir()
                write_results(folder / method, lg, res, cfg, gt)
            rows.append((method, res.metrics))
    final = out if out is not None else Path("results/latest").resolve()
    t = Table(title=f"evoslam demo: thesis world, seed {seed}")
    for c in ("method", "ATE RMSE \\[m]", "RPE \\[m]", "map IoU", "wall \\[s]"):
        t.add_column(c)
    for method, m in rows:
        assert m.truth is not None and m.truth.trajectory and m.truth.map  # simulated: known
        t.add_row(
            method,
            f"{m.truth.trajectory.ate_rmse:.3f}",
            f"{m.truth.trajectory.rpe_trans_mean:.4f}",
            f"{m.truth.map.map_iou:.3f}",
            f"{m.wall_s:.2f}",
        )
    out_console.print(t)
    folders = ", ".join(f"{r[0]}/" for r in rows)
    out_console.print(
        f"results: {final}/ (world/: simulated log and truth; {folders}: "
        f"results folders) in {time.perf_counter() - t0:.1f} s"
    )
