"""The original GA over robot paths (thesis chapter 4), on the evolutionary core.

Generation 0 holds raw odometry (individual 0) and random individuals; each
generation keeps the ``elitism`` best, fills the rest by q-tournament
selection, crossover and fixed-value mutation, and scores only the new
individuals (every scored path counts as an evaluation). The loop and the
operators are :mod:`evoslam.evolve.core`'s; this module makes a path problem of
the chromosome and the fitness, and keeps the history a run reports.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from evoslam.config import GAConfig
from evoslam.evolve.chromosome import PathChromosome
from evoslam.evolve.core import FixedMutation, Loop, Mutation, evolve, ranks
from evoslam.evolve.core import initial as initial_genes
from evoslam.fitness.grid import FitnessResult

Array = NDArray[np.float64]
Fitness = Callable[[Array], FitnessResult]
Progress = Callable[[int, dict[str, Any]], None]
Track = Callable[[Array], dict[str, float]]  # best path (N, 3) -> extra history columns

__all__ = ["GAResult", "history_row", "initial_population", "ranks", "run_ga"]


@dataclass
class GAResult:
    genes: Array  # best individual's genes (G,)
    path: Array  # its path (N, 3)
    best: dict[str, float]  # its fitness and raw terms
    history: list[dict[str, Any]] = field(default_factory=list)
    evaluations: int = 0


def history_row(gen: int, evaluations: int, fit: FitnessResult) -> dict[str, Any]:
    v = fit.values
    b = int(np.argmax(v))
    row = {
        "generation": gen,
        "evaluations": evaluations,
        "best": float(v[b]),
        "mean": float(v.mean()),
        "worst": float(v.min()),
    }
    row.update({f"best_{k}": float(t[b]) for k, t in fit.terms.items()})
    return row


def initial_population(
    chrom: PathChromosome, size: int, spread: float, rng: np.random.Generator
) -> Array:
    """Individual 0 is raw odometry (all genes 0); the rest uniform in ±spread × bound."""
    return initial_genes(size, chrom.bounds, spread, rng)


Initial = Callable[[PathChromosome, int, float, np.random.Generator], Array]


def run_ga(
    chrom: PathChromosome,
    fitness: Fitness,
    cfg: GAConfig,
    rng: np.random.Generator,
    progress: Progress | None = None,
    mutation: Mutation | None = None,
    track: Track | None = None,
    initial: Initial | None = None,
    max_evaluations: int | None = None,
) -> GAResult:
    """Run the GA over paths; ``progress(generation, history_row)`` is called after every
    generation.

    It stops after ``cfg.generations`` or once ``max_evaluations`` paths were scored.
    ``mutation`` replaces the fixed mutation (HOM passes its particle-filter mutation);
    ``track(best path)`` adds its columns to every history row; ``initial`` replaces
    :func:`initial_population` (e.g. to start from a given path).
    """
    mutation = mutation or FixedMutation(
        cfg.p_mutation, cfg.mutation_step * chrom.bounds, chrom.bounds
    )
    genes = (initial or initial_population)(chrom, cfg.population, cfg.init_spread, rng)
    history: list[dict[str, Any]] = []

    def log(gen: int, evaluations: int, genes: Array, fit: FitnessResult) -> None:
        row = history_row(gen, evaluations, fit)
        if track:
            row.update(track(chrom.decode(genes[int(np.argmax(fit.values))])[0]))
        history.append(row)
        if progress:
            progress(gen, row)

    # cuts at whole segments: a segment's two genes (distance, heading) stay together
    loop = Loop(
        cfg.population,
        cfg.generations,
        cfg.elitism,
        cfg.q,
        cfg.crossover,
        cfg.p_crossover,
        2,
        max_evaluations,
    )
    out = evolve(genes, lambda g: fitness(chrom.decode(g)), loop, mutation, rng, log)
    b = out.best
    return GAResult(
        out.genes[b].copy(), chrom.decode(out.genes[b])[0], out.fit.row(b), history, out.evaluations
    )
