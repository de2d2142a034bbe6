"""How good a path can the path chromosome represent? (chapter 5 analysis)

Fits each segment's genes to the true path of a simulated world (distance scale and
heading change per segment), clips them to the gene bounds, and prints the Layer 2 fitness
and ATE of raw odometry, the fitted ("oracle") path, the clipped one and the truth, and the
share of true corrections that lie outside the bounds. Then it runs the GA and HOM for
``--evaluations`` with the clipped path as individual 0 instead of raw odometry: where they end
shows whether the fitness's optimum near the truth is accurate (then a method that ends
elsewhere from raw odometry failed to find that basin, not the fitness). Last, it prints the
fitness along the straight line in gene space between the two ends of each pair of runs: a
barrier would show as a dip.

    python benchmarks/representable_optimum.py [--world thesis] [--sim-seed 1] [--seeds 2]
"""

from __future__ import annotations

import argparse

import numpy as np

from evoslam.config import RunConfig
from evoslam.evolve.chromosome import PathChromosome
from evoslam.evolve.ga import initial_population
from evoslam.evolve.pipeline import optimise
from evoslam.fitness.grid import PathFitness
from evoslam.metrics import trajectory_error
from evoslam.sim import load_world, simulate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--world", default="thesis")
    ap.add_argument("--sim-seed", type=int, default=1)
    ap.add_argument("--seeds", type=int, default=2, help="optimiser seeds per method")
    ap.add_argument("--evaluations", type=int, default=8000)
    a = ap.parse_args()
    sim = simulate(load_world(a.world), None, a.sim_seed)
    cfg = RunConfig(pipeline="path", method="ga")
    chrom = PathChromosome.from_odometry(sim.log.odom, cfg.chromosome)
    genes = chrom.genes_of(sim.truth)
    outside = np.abs(genes) > chrom.bounds
    fit = PathFitness(sim.log, cfg.fitness)
    print(
        f"{a.world} (simulation seed {a.sim_seed}): {chrom.n_segments} segments; "
        f"{outside.mean():.1%} of the true corrections lie outside the gene bounds "
        f"(largest {np.max(np.abs(genes) / chrom.bounds):.2f}× its bound)"
    )
    print(f"{'path':>22} {'Layer 2 fitness':>16} {'ATE [m]':>8}")
    for name, path in (
        ("raw odometry", sim.log.odom),
        ("fitted genes", chrom.decode(genes)[0]),
        ("fitted, clipped", chrom.decode(np.clip(genes, -chrom.bounds, chrom.bounds))[0]),
        ("truth", sim.truth),
    ):
        ate = trajectory_error(sim.log.times, path, sim.log.times, sim.truth)[0]["ate_rmse"]
        print(f"{name:>22} {fit(path).values[0]:>16.4f} {ate:>8.3f}")
    clipped = np.clip(genes, -chrom.bounds, chrom.bounds)

    def start_there(ch, size, spread, rng):
        pop = initial_population(ch, size, spread, rng)
        pop[0] = clipped
        return pop

    print(f"GA and HOM, {a.evaluations} evaluations, from raw odometry and from the clipped path:")
    for method in ("ga", "hom"):
        run = RunConfig(
            pipeline="path",
            method=method,
            ga={"generations": 100000},
            budget={"max_evaluations": a.evaluations},
        )
        for seed in range(1, a.seeds + 1):
            row = []
            ends = []
            for initial in (None, start_there):
                res = optimise(run, chrom, fit, np.random.default_rng(seed), initial=initial)
                ate = trajectory_error(sim.log.times, res.path, sim.log.times, sim.truth)[0][
                    "ate_rmse"
                ]
                row.append(f"fitness {res.best['fitness']:.4f}, ATE {ate:.3f}")
                ends.append(res.genes)
            print(
                f"{method:>4} seed {seed}: from odometry {row[0]}; from the clipped path {row[1]}"
            )
            # is there a barrier between the two ends? fitness along the straight line
            t = np.linspace(0.0, 1.0, 11)[:, None]
            line = fit(chrom.decode((1 - t) * ends[0] + t * ends[1])).values
            print(
                f"{'':>4}   fitness on the straight line from the first to the second: "
                + " ".join(f"{v:.3f}" for v in line)
            )


if __name__ == "__main__":
    main()
