"""Line extraction and LBGAOM speed and accuracy (issue 6 targets).

Prints:
1. the time to extract lines from every scan of the shared Intel log, next to the
   time to read it;
2. one LBGAOM (line) fitness evaluation of a candidate path against one Layer 2
   evaluation on the same simulated log, their ratio, and the primitives each scores;
3. ATE reached by LBGAOM (population 80) and by the pixel-based GA (Layer 2, population
   40) at an equal wall-time budget on the three indoor navigation paths of chapter 6, one
   simulated log per seed, and per path the median over seeds against the target.

    python benchmarks/lines.py [--seeds 5] [--evaluations 3000]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from evoslam.config import GAConfig, RunConfig
from evoslam.config.methods import LBGAOM_POPULATION
from evoslam.evolve.pipeline import line_fitness
from evoslam.fitness.grid import PathFitness
from evoslam.io.carmen import read_carmen
from evoslam.io.trajectory import Trajectory
from evoslam.lines import extract_lines
from evoslam.metrics import trajectory_error
from evoslam.run.steps import estimate
from evoslam.sim import load_world, simulate


def data_dir() -> Path:
    default = Path(__file__).resolve().parent.parent.parent / "shared" / "datasets"
    return Path(os.environ.get("EVOSLAM_DATA", default))


def per_call(fn, paths, repeat: int = 5) -> float:
    fn(paths)
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn(paths)
        best = min(best, time.perf_counter() - t0)
    return best / len(paths)


def extraction() -> None:
    intel = data_dir() / "intel.clf.gz"
    if not intel.exists():
        print(f"1. (skipped: {intel} not found)")
        return
    t0 = time.perf_counter()
    log = read_carmen(intel)
    t_read = time.perf_counter() - t0
    extract_lines(log)  # compile
    t0 = time.perf_counter()
    lines = extract_lines(log)
    t_lines = time.perf_counter() - t0
    print(
        f"1. Intel: {len(log)} scans read in {t_read:.2f} s; lines extracted in "
        f"{t_lines:.3f} s ({len(lines)} segments, {len(lines) / len(log):.1f} per scan, "
        f"{lines.scans_without_lines} scans without lines) — {t_read / t_lines:.0f}x faster "
        "than reading"
    )


def evaluation_speed() -> None:
    sim = simulate(load_world("thesis"), None, 1)
    log = sim.log
    cfg = RunConfig(pipeline="path", method="lbgaom")
    lf, _ = line_fitness(log, cfg)
    pf = PathFitness(log, cfg.fitness)
    rng = np.random.default_rng(0)
    paths = np.stack([sim.truth + rng.normal(0, 0.01, sim.truth.shape) for _ in range(40)])
    t_line = per_call(lf, paths)
    t_l2 = per_call(pf, paths)
    print(f"2. thesis world ({len(log)} scans): one evaluation, population of 40 scored at once")
    print(
        f"   Layer 2 (pixels): {1e3 * t_l2:.3f} ms, {pf.cell_updates // max(pf.evaluations, 1)}"
        " cell updates per path"
    )
    print(f"   LBGAOM (lines):   {1e3 * t_line:.3f} ms, {lf.primitives} segments per path")
    print(f"   ratio Layer 2 / lines: {t_l2 / t_line:.1f}x (target >= 10x)")


def equal_time(seeds: int, evaluations: int) -> None:
    print(
        f"3. equal wall time on the chapter 6 navigation paths: the GA (Layer 2) runs "
        f"{evaluations} evaluations; LBGAOM's ATE is read at the GA's run time"
    )
    print(
        f"{'path':>15} {'seed':>4} {'odometry':>9} {'GA time':>8} {'GA ATE':>7} "
        f"{'LB ATE':>7} {'GA evals':>9} {'LB evals':>9}"
    )
    verdicts = []
    for world in ("thesis:offices", "thesis:lab", "thesis:hall"):
        ates: dict[str, list[float]] = {"ga": [], "lbgaom": []}
        for seed in range(1, seeds + 1):
            sim = simulate(load_world(world), None, seed)
            truth = Trajectory(sim.log.times, sim.truth)
            out = {}
            # LBGAOM's cheap evaluations afford a population twice the GA's at equal time
            for method, n, pop in (
                ("ga", evaluations, GAConfig().population),
                ("lbgaom", 15 * evaluations, LBGAOM_POPULATION),
            ):
                cfg = RunConfig(
                    pipeline="path",
                    method=method,
                    seed=seed,
                    ga={"generations": 100000, "population": pop, "track_truth": True},
                    budget={"max_evaluations": n},
                )
                out[method] = estimate(sim.log, cfg, truth=truth)[2]
            t = out["ga"][-1]["wall_s"]
            within = [h for h in out["lbgaom"] if h["wall_s"] <= t] or out["lbgaom"][:1]
            ates["ga"].append(out["ga"][-1]["ate"])
            ates["lbgaom"].append(within[-1]["ate"])
            odo = trajectory_error(sim.log.times, sim.log.odom, truth.times, truth.poses)[0]
            print(
                f"{world:>15} {seed:>4} {odo['ate_rmse']:>9.3f} {t:>7.2f}s "
                f"{ates['ga'][-1]:>7.3f} {ates['lbgaom'][-1]:>7.3f} "
                f"{out['ga'][-1]['evaluations']:>9} {within[-1]['evaluations']:>9}"
            )
        ga, lb = float(np.median(ates["ga"])), float(np.median(ates["lbgaom"]))
        verdicts.append(
            f"{world}: median ATE LBGAOM {lb:.3f} m, GA {ga:.3f} m "
            f"({'no worse' if lb <= ga else 'worse'})"
        )
    print("   at equal wall time (median over seeds; target: LBGAOM no worse on every path):")
    for v in verdicts:
        print(f"   {v}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument(
        "--evaluations",
        type=int,
        default=3000,
        help="the GA's budget; LBGAOM runs until the GA's wall time",
    )
    a = ap.parse_args()
    extraction()
    evaluation_speed()
    equal_time(a.seeds, a.evaluations)


if __name__ == "__main__":
    main()
