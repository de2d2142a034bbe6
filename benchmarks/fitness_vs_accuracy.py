"""Does any variant of the map fitness order the plateau's paths by accuracy? (chapter 5)

Runs each method for ``--evaluations`` from raw odometry on a simulated world, keeps every
run's best path, and rescores all of them with variants of the Layer 2 fitness: the default
(every 4th beam, 4 sampled free points per beam, 0.1 m cells), every beam, every beam with
exactly traced free cells, 0.05 m and 0.2 m cells, each of its two terms alone, and the
default with an odometry prior (minus λ × the mean squared gene in units of its bound).
For each variant it prints Spearman's ρ between the fitness and the ATE over all paths
(strongly negative: the variant ranks accurate paths first), the true path's fitness and the
median fitness per method. Also: where along the path each method's heading error
accumulates, and the fitness and ATE after replacing the K lowest frequencies (DCT) of each
path's gene error by the truth's — whether fixing only the global shape of a path keeps its
local fit.

    python benchmarks/fitness_vs_accuracy.py [--world thesis] [--seeds 3] [--methods ga,hom,es,pf]
        [--plot docs/results/ch5/fitness_vs_accuracy.png]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.fft import dct, idct
from scipy.stats import spearmanr

from evoslam.config import FitnessConfig, RunConfig
from evoslam.evolve.chromosome import PathChromosome
from evoslam.evolve.pipeline import optimise
from evoslam.fitness.grid import PathFitness
from evoslam.io.mapfile import MapImage
from evoslam.metrics import trajectory_error
from evoslam.plots import plot_paths_and_profiles
from evoslam.sim import load_world, simulate

VARIANTS: dict[str, dict] = {
    "default": {},
    "every beam": {"beam_stride": 1},
    "every beam, traced free cells": {"beam_stride": 1, "free_samples": 0},
    "0.05 m cells": {"resolution": 0.05},
    "0.2 m cells": {"resolution": 0.2},
    "f1 only": {"w2": 0.0},
    "f2 only": {"w1": 0.0},
}
PRIORS = (0.1, 0.4)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--world", default="thesis")
    ap.add_argument("--sim-seed", type=int, default=1)
    ap.add_argument("--seeds", type=int, default=3, help="optimiser seeds per method")
    ap.add_argument("--first-seed", type=int, default=101)
    ap.add_argument("--methods", default="ga,hom,es,pf")
    ap.add_argument("--evaluations", type=int, default=8000)
    ap.add_argument(
        "--plot",
        metavar="PNG",
        help="draw each method's median-ATE path and its heading error along the path",
    )
    a = ap.parse_args()
    sim = simulate(load_world(a.world), None, a.sim_seed)
    base = RunConfig(pipeline="path")
    chrom = PathChromosome.from_odometry(sim.log.odom, base.chromosome)
    fit = PathFitness(sim.log, base.fitness)

    def ate(path: np.ndarray) -> float:
        return trajectory_error(sim.log.times, path, sim.log.times, sim.truth)[0]["ate_rmse"]

    methods, paths, genes, ates = [], [], [], []
    t0 = time.perf_counter()
    for method in a.methods.split(","):
        run = RunConfig(
            pipeline="path",
            method=method,
            ga={"generations": 100000},
            budget={"max_evaluations": a.evaluations},
        )
        for seed in range(a.first_seed, a.first_seed + a.seeds):
            res = optimise(run, chrom, fit, np.random.default_rng(seed))
            methods.append(method)
            paths.append(res.path)
            genes.append(res.genes)
            ates.append(ate(res.path))
    names = np.array(methods)
    P, G, A = np.stack(paths), np.stack(genes), np.array(ates)
    print(
        f"{a.world}: {len(A)} runs ({a.seeds} seeds × {a.methods}, {a.evaluations} "
        f"evaluations) in {time.perf_counter() - t0:.0f} s"
    )
    print(
        "median ATE [m]: "
        + ", ".join(f"{m} {np.median(A[names == m]):.3f}" for m in dict.fromkeys(methods))
    )

    def report(label: str, values: np.ndarray, truth: float) -> None:
        per = ", ".join(f"{m} {np.median(values[names == m]):.4f}" for m in dict.fromkeys(methods))
        rho = f"{spearmanr(values, A)[0]:+.2f}" if len(A) >= 3 else "n/a (< 3 runs)"
        print(f"{label:>34}: ρ(fitness, ATE) {rho}; truth {truth:.4f}; median {per}")

    for label, over in VARIANTS.items():
        f = PathFitness(sim.log, FitnessConfig(**{**base.fitness.model_dump(), **over}))
        report(label, f(P).values, float(f(sim.truth[None]).values[0]))
    default = fit(P).values
    true = chrom.genes_of(sim.truth)
    prior = ((G / chrom.bounds) ** 2).mean(axis=1)
    for lam in PRIORS:
        report(
            f"default − {lam} × mean (gene/bound)²",
            default - lam * prior,
            float(fit(sim.truth[None]).values[0] - lam * np.mean((true / chrom.bounds) ** 2)),
        )

    # where the error is: the heading error accumulated up to each segment (the path's heading
    # genes minus the truth's, summed), median of its magnitude over each method's runs
    cum = np.degrees(np.abs(np.cumsum(G[:, 1::2] - true[1::2], axis=1)))
    cols = range(0, chrom.n_segments, max(1, chrom.n_segments // 13))
    print(
        "median |heading error| [°] accumulated up to segment " + " ".join(f"{c:>4}" for c in cols)
    )
    for m in dict.fromkeys(methods):
        print(f"{m:>52} " + " ".join(f"{np.median(cum[names == m, c]):>4.1f}" for c in cols))

    if a.plot:
        median_run = {
            m: int(np.flatnonzero(names == m)[np.argsort(A[names == m])[(names == m).sum() // 2]])
            for m in dict.fromkeys(methods)
        }
        w = sim.world
        plot_paths_and_profiles(
            a.plot,
            MapImage(
                np.where(w.occupied, 0, 254).astype(np.uint8),
                w.resolution,
                np.asarray(w.origin, dtype=float),
            ),
            sim.truth,
            {f"{m} (ATE {A[i]:.3f} m)": P[i] for m, i in median_run.items()},
            np.searchsorted(chrom.segment, np.arange(chrom.n_segments)),
            {m: np.median(cum[names == m], axis=0) for m in dict.fromkeys(methods)},
            "median |heading error| accumulated [°]",
            f"{a.world}: each method's run of median ATE (left) and its heading error "
            f"(right, median over {a.seeds} runs)",
        )
        print(f"wrote {a.plot}")

    print(
        "replacing the K lowest frequencies of the gene error by the truth's "
        "(median fitness / ATE over all runs):"
    )
    for K in (2, 8, 16):
        fixed = G.copy()
        for kind in (slice(0, None, 2), slice(1, None, 2)):
            err = dct(G[:, kind] - true[kind], norm="ortho", axis=1)
            err[:, K:] = 0.0
            fixed[:, kind] = G[:, kind] - idct(err, norm="ortho", axis=1)
        fp = chrom.decode(fixed)
        fv = fit(fp).values
        print(
            f"  K = {K:>2}: {np.median(fv):.4f} / {np.median([ate(p) for p in fp]):.3f} m "
            f"(before {np.median(default):.4f} / {np.median(A):.3f} m)"
        )


if __name__ == "__main__":
    main()
