"""Line extraction and LBGAOM speed and accuracy (issue 6 targets).

Prints:
1. the time to extract lines from every scan of the shared Intel log, next to the
   time to read it;
2. one LBGAOM (line) fitness evaluation of a candidate path against one Layer 2
   evaluation on the same simulated log, their ratio, and the primitives each scores;
3. ATE reached by LBGAOM and by the pixel-based GA (Layer 2) at an equal wall-time
   budget on the indoor worlds, over seeds.

    python benchmarks/lines.py [--seeds 3] [--seconds 3]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from evoslam.config import RunConfig
from evoslam.evolve.chromosome import PathChromosome
from evoslam.fitness import PathFitness
from evoslam.io.carmen import read_carmen
from evoslam.lines import extract_lines
from evoslam.metrics import trajectory_error
from evoslam.run import line_fitness, optimise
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
    print(f"1. Intel: {len(log)} scans read in {t_read:.2f} s; lines extracted in "
          f"{t_lines:.3f} s ({len(lines)} segments, {len(lines) / len(log):.1f} per scan, "
          f"{lines.scans_without_lines} scans without lines) — {t_read / t_lines:.0f}x faster "
          "than reading")


def evaluation_speed() -> None:
    sim = simulate(load_world("thesis"), None, 1)
    log = sim.log
    cfg = RunConfig(pipeline="path", method="lbgaom")
    lf, info = line_fitness(log, cfg)
    pf = PathFitness(log, cfg.fitness)
    rng = np.random.default_rng(0)
    paths = np.stack([sim.truth + rng.normal(0, 0.01, sim.truth.shape) for _ in range(40)])
    t_line = per_call(lf, paths)
    t_l2 = per_call(pf, paths)
    print(f"2. thesis world ({len(log)} scans): one evaluation, population of 40 scored at once")
    print(f"   Layer 2 (pixels): {1e3 * t_l2:.3f} ms, {pf.cell_updates // max(pf.evaluations, 1)}"
          " cell updates per path")
    print(f"   LBGAOM (lines):   {1e3 * t_line:.3f} ms, {info['primitives_per_evaluation']} "
          "segments per path")
    print(f"   ratio Layer 2 / lines: {t_l2 / t_line:.1f}x (target >= 10x)")


def equal_time(seeds: int, seconds: float) -> None:
    print(f"3. equal wall-time budget ({seconds:g} s per run): ATE [m]")
    print(f"{'world':>8} {'seed':>4} {'odometry':>9} {'GA L2':>7} {'LBGAOM':>7} {'GA evals':>9} "
          f"{'LB evals':>9}")
    wins = 0
    total = 0
    for world in ("thesis", "room"):
        for seed in range(1, seeds + 1):
            sim = simulate(load_world(world), None, seed)
            log = sim.log

            def ate(p, log=log, truth=sim.truth):
                return trajectory_error(log.times, p, log.times, truth)[0]["ate_rmse"]

            out = {}
            for method in ("ga", "lbgaom"):
                cfg = RunConfig(pipeline="path", method=method, seed=seed)
                chrom = PathChromosome.from_odometry(log.odom, cfg.ga)
                fit = line_fitness(log, cfg)[0] if method == "lbgaom" else PathFitness(
                    log, cfg.fitness)
                per = per_call(fit, np.repeat(log.odom[None], cfg.ga.population, axis=0), 3)
                n = max(cfg.ga.population * 2, int(seconds / max(per, 1e-6)))
                cfg = RunConfig(pipeline="path", method=method, seed=seed,
                                ga={"generations": 100000, "max_evaluations": n})
                fit.evaluations = 0
                t0 = time.perf_counter()
                res = optimise(cfg, chrom, fit, np.random.default_rng(seed))
                out[method] = (ate(res.path), res.evaluations, time.perf_counter() - t0)
            total += 1
            wins += out["lbgaom"][0] <= out["ga"][0]
            print(f"{world:>8} {seed:>4} {ate(log.odom):>9.3f} {out['ga'][0]:>7.3f} "
                  f"{out['lbgaom'][0]:>7.3f} {out['ga'][1]:>9} {out['lbgaom'][1]:>9}")
    print(f"   LBGAOM no worse than the GA on {wins} of {total} runs")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=3.0)
    a = ap.parse_args()
    extraction()
    evaluation_speed()
    equal_time(a.seeds, a.seconds)


if __name__ == "__main__":
    main()
