"""How good a path can the path chromosome represent? (chapter 5 analysis)

Fits each segment's genes to the true path of a simulated world (distance scale and
heading change per segment), clips them to the gene bounds, and prints the Layer 2 fitness
and ATE of raw odometry, the fitted ("oracle") path, the clipped one and the truth, and the
share of true corrections that lie outside the bounds.

    python benchmarks/representable_optimum.py [--world thesis] [--sim-seed 1]
"""

from __future__ import annotations

import argparse

import numpy as np

from evoslam import geometry
from evoslam.config import RunConfig
from evoslam.evolve.chromosome import PathChromosome
from evoslam.fitness import PathFitness
from evoslam.metrics import trajectory_error
from evoslam.sim import load_world, simulate


def fitted_genes(chrom: PathChromosome, truth: np.ndarray) -> np.ndarray:
    """Per segment: the true travel over the odometry's, minus 1, and the true heading change
    minus the odometry's."""
    true_steps = geometry.increments(truth)
    true_travel = np.hypot(true_steps[:, 0], true_steps[:, 1])
    odo_travel = np.hypot(chrom.steps[:, 0], chrom.steps[:, 1])
    S = chrom.n_segments
    seg = chrom.segment
    genes = np.empty(2 * S)
    genes[0::2] = (np.bincount(seg, true_travel, S) / np.bincount(seg, odo_travel, S)) - 1.0
    genes[1::2] = np.bincount(seg, true_steps[:, 2], S) - np.bincount(seg, chrom.steps[:, 2], S)
    return genes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--world", default="thesis")
    ap.add_argument("--sim-seed", type=int, default=1)
    a = ap.parse_args()
    sim = simulate(load_world(a.world), None, a.sim_seed)
    cfg = RunConfig(pipeline="path", method="ga")
    chrom = PathChromosome.from_odometry(sim.log.odom, cfg.ga)
    genes = fitted_genes(chrom, sim.truth)
    outside = np.abs(genes) > chrom.bounds
    fit = PathFitness(sim.log, cfg.fitness)
    print(f"{a.world} (simulation seed {a.sim_seed}): {chrom.n_segments} segments; "
          f"{outside.mean():.1%} of the true corrections lie outside the gene bounds "
          f"(largest {np.max(np.abs(genes) / chrom.bounds):.2f}× its bound)")
    print(f"{'path':>22} {'Layer 2 fitness':>16} {'ATE [m]':>8}")
    for name, path in (("raw odometry", sim.log.odom), ("fitted genes", chrom.decode(genes)[0]),
                       ("fitted, clipped", chrom.decode(np.clip(genes, -chrom.bounds,
                                                                chrom.bounds))[0]),
                       ("truth", sim.truth)):
        ate = trajectory_error(sim.log.times, path, sim.log.times, sim.truth)[0]["ate_rmse"]
        print(f"{name:>22} {fit(path).values[0]:>16.4f} {ate:>8.3f}")


if __name__ == "__main__":
    main()
