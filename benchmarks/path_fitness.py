"""Path fitness speed and GA accuracy on the built-in `thesis` world (issue 3 targets).

Prints:
1. the time of one Layer 2 evaluation of a candidate path — evoslam's numba
   kernel (sampled free space, the GA's default, and exact beam tracing) and a
   straightforward reference (per-beam ``skimage.draw.line`` in Python, exact
   tracing) measured in the same process — with the ratios and cells updated
   per second;
2. ATE of raw odometry, of the GA with Layer 2 and with Layer 1 fitness at the
   same budget (population 40, 80 generations), over 5 seeds, with time per run
   and per evaluation.

    python benchmarks/path_fitness.py [--seeds 5] [--quick]

Needs the test extras (scikit-image), which `make test` installs.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from skimage.draw import line

from evoslam.config import ChromosomeConfig, FitnessConfig, GAConfig
from evoslam.evolve.chromosome import PathChromosome
from evoslam.evolve.ga import run_ga
from evoslam.fitness.grid import PathFitness, beam_points
from evoslam.metrics import trajectory_error
from evoslam.sim import SimConfig, load_world, simulate


def reference_layer2(log, path, cfg: FitnessConfig, ref: PathFitness) -> tuple[float, int]:
    """Layer 2 fitness of one path the straightforward way: every beam by skimage's line.

    Same cell partition as ``ref`` (its anchor): F1 depends on where cell borders fall.
    """
    hits, free, sensor = beam_points(log, cfg)  # free = beam ends to trace to (free_samples 0)
    res = cfg.resolution
    lo = ref.anchor - res * np.ceil((ref.anchor - path[:, :2].min(0) + 12.0) / res)
    shape = (
        int((path[:, 1].max() - lo[1] + 12) / res) + 1,
        int((path[:, 0].max() - lo[0] + 12) / res) + 1,
    )
    H = np.zeros(shape, np.int64)
    M = np.zeros(shape, np.int64)
    updates = 0
    for i in range(len(path)):
        x, y, th = path[i]
        c, s = np.cos(th), np.sin(th)
        sx, sy = x + c * sensor[0] - s * sensor[1], y + s * sensor[0] + c * sensor[1]
        r0, c0 = int((sy - lo[1]) // res), int((sx - lo[0]) // res)
        for j in range(hits.shape[1]):
            hx, hy = hits[i, j]
            if not np.isnan(hx):
                H[
                    int((y + s * hx + c * hy - lo[1]) // res),
                    int((x + c * hx - s * hy - lo[0]) // res),
                ] += 1
                updates += 1
            fx, fy = free[i, j]
            if np.isnan(fx):
                continue
            r1 = int((y + s * fx + c * fy - lo[1]) // res)
            c1 = int((x + c * fx - s * fy - lo[0]) // res)
            rr, cc = line(r0, c0, r1, c1)
            M[rr[:-1], cc[:-1]] += 1
            updates += len(rr) - 1
    n_hits = H.sum()
    F1 = n_hits / max(np.count_nonzero(H), 1)
    f2 = 1.0 - np.minimum(H, M).sum() / max(n_hits, 1)
    return cfg.w1 * F1 / ref.f1_reference + cfg.w2 * f2, updates


def timed(fn, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def speed() -> None:
    sim = simulate(load_world("thesis"), SimConfig(), seed=1)
    log, truth = sim.log, sim.truth
    print(
        f"thesis world: {len(log)} scans, {log.n_beams} beams, {log.odometry_length:.0f} m odometry"
    )
    print("\n1. one Layer 2 evaluation of a candidate path (every 4th beam, 0.1 m grid)")
    rows = []
    for label, samples in (("evoslam, 4 free samples/beam", 4), ("evoslam, traced beams", 0)):
        cfg = FitnessConfig(layer=2, free_samples=samples)
        f = PathFitness(log, cfg)
        f(truth)  # compile and warm up
        n0, u0 = f.evaluations, f.cell_updates
        t = timed(lambda f=f: f(truth), 20)
        upd = (f.cell_updates - u0) / (f.evaluations - n0)
        rows.append((label, t, upd, f(truth).values[0], f))
    cfg0 = FitnessConfig(layer=2, free_samples=0)
    t_ref = timed(lambda: reference_layer2(log, truth, cfg0, rows[1][4]), 2)
    val_ref, upd_ref = reference_layer2(log, truth, cfg0, rows[1][4])
    print(
        f"{'implementation':<34} {'ms':>9} {'cells/eval':>11} {'Mcells/s':>9} "
        f"{'fitness':>8} {'speed-up':>9}"
    )
    print(
        f"{'reference (skimage line, Python)':<34} {1e3 * t_ref:>9.2f} {upd_ref:>11.0f} "
        f"{upd_ref / t_ref / 1e6:>9.1f} {val_ref:>8.4f} {'1.0x':>9}"
    )
    for label, t, upd, val, _ in rows:
        print(
            f"{label:<34} {1e3 * t:>9.3f} {upd:>11.0f} {upd / t / 1e6:>9.1f} {val:>8.4f} "
            f"{t_ref / t:>8.0f}x"
        )
    print(
        f"ratio reference / evoslam: {t_ref / rows[0][1]:.0f}x (GA default), "
        f"{t_ref / rows[1][1]:.0f}x (same exact tracing; target >= 20x)"
    )


def accuracy(seeds: int, generations: int) -> None:
    print(
        f"\n2. GA on the thesis world (population 40, {generations} generations, 2 m segments,"
        " bounds 4 % / 1°, q = 3, uniform crossover 0.8, p_mutation 0.05)"
    )
    print(
        f"{'seed':>4} {'ATE odom':>9} {'ATE L2':>8} {'ATE L1':>8} {'L2 s':>6} {'L1 s':>6} "
        f"{'ms/eval':>8} {'F L2 odo→best':>16}"
    )
    res = []
    for seed in range(1, seeds + 1):
        sim = simulate(load_world("thesis"), SimConfig(), seed=seed)
        log, truth = sim.log, sim.truth

        def ate(path, log=log, truth=truth):
            return trajectory_error(log.times, path, log.times, truth)[0]["ate_rmse"]

        cfg = GAConfig(generations=generations)
        chrom = PathChromosome.from_odometry(log.odom, ChromosomeConfig())
        out = {"odom": ate(log.odom)}
        for layer in (2, 1):
            f = PathFitness(log, FitnessConfig(layer=layer))
            f0 = f(log.odom).values[0]
            f.evaluations = 0
            t0 = time.perf_counter()
            r = run_ga(chrom, f, cfg, np.random.default_rng(seed))
            dt = time.perf_counter() - t0
            out[layer] = (ate(r.path), dt, 1e3 * dt / f.evaluations, f0, r.best["fitness"])
        res.append(out)
        print(
            f"{seed:>4} {out['odom']:>9.3f} {out[2][0]:>8.3f} {out[1][0]:>8.3f} "
            f"{out[2][1]:>6.2f} {out[1][1]:>6.2f} {out[2][2]:>8.3f} "
            f"{out[2][3]:>7.3f}→{out[2][4]:.3f}"
        )
    odo = np.array([r["odom"] for r in res])
    l2 = np.array([r[2][0] for r in res])
    l1 = np.array([r[1][0] for r in res])
    print(
        f"mean ATE: odometry {odo.mean():.3f} m, GA Layer 2 {l2.mean():.3f} m "
        f"({l2.mean() / odo.mean():.2f} of odometry; worst seed {np.max(l2 / odo):.2f}), "
        f"GA Layer 1 {l1.mean():.3f} m"
    )
    print(f"Layer 2 better than Layer 1 on {int(np.sum(l2 < l1))} of {len(res)} seeds")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="20 generations, 2 seeds")
    a = ap.parse_args()
    speed()
    accuracy(2 if a.quick else a.seeds, 20 if a.quick else 80)


if __name__ == "__main__":
    main()
