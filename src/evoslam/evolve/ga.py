"""The original GA over robot paths (thesis chapter 4).

Generation 0 holds raw odometry (individual 0) and random individuals; each
generation keeps the ``elitism`` best, fills the rest by q-tournament
selection, crossover and fixed-value mutation, and scores only the new
individuals (every scored path counts as an evaluation).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from evoslam.config import GAConfig
from evoslam.evolve.chromosome import PathChromosome
from evoslam.evolve.operators import crossover, fixed_mutation, tournament
from evoslam.fitness import FitnessResult

Array = NDArray[np.float64]
Fitness = Callable[[Array], FitnessResult]
Progress = Callable[[int, dict[str, Any]], None]
Track = Callable[[Array], dict[str, float]]  # best path (N, 3) -> extra history columns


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
    row = {"generation": gen, "evaluations": evaluations, "best": float(v[b]),
           "mean": float(v.mean()), "worst": float(v.min())}
    row.update({f"best_{k}": float(t[b]) for k, t in fit.terms.items()})
    return row


def initial_population(chrom: PathChromosome, size: int, spread: float,
                       rng: np.random.Generator) -> Array:
    """Individual 0 is raw odometry (all genes 0); the rest uniform in ±spread × bound."""
    genes = rng.uniform(-1.0, 1.0, (size, chrom.n_genes)) * (spread * chrom.bounds)
    genes[0] = 0.0
    return genes


def _take(fit: FitnessResult, idx: NDArray[np.intp]) -> FitnessResult:
    return FitnessResult(fit.values[idx], {k: v[idx] for k, v in fit.terms.items()})


def _concat(a: FitnessResult, b: FitnessResult) -> FitnessResult:
    return FitnessResult(np.concatenate([a.values, b.values]),
                         {k: np.concatenate([a.terms[k], b.terms[k]]) for k in a.terms})


class Mutation(Protocol):
    """Mutates children in place of the GA's fixed mutation; may score them itself.

    Returns the new genes, their fitness (or None: the GA scores them) and the
    number of paths it scored.
    """

    def __call__(self, children: Array, parent_rank: Array, score: Fitness,
                 rng: np.random.Generator) -> tuple[Array, FitnessResult | None, int]: ...


@dataclass
class FixedMutation:
    """The thesis' common mutation: each gene with probability p gets ±δ."""

    p: float
    step: Array
    bounds: Array

    def __call__(self, children: Array, parent_rank: Array, score: Fitness,
                 rng: np.random.Generator) -> tuple[Array, FitnessResult | None, int]:
        out, _ = fixed_mutation(children, self.p, self.step, self.bounds, rng)
        return out, None, 0


def ranks(values: Array) -> Array:
    """Rank in [0, 1] of each individual, 1 = best (ties broken by position)."""
    order = np.argsort(values, kind="stable")
    r = np.empty(len(values))
    r[order] = np.arange(len(values)) / max(len(values) - 1, 1)
    return r


Initial = Callable[[PathChromosome, int, float, np.random.Generator], Array]


def run_ga(chrom: PathChromosome, fitness: Fitness, cfg: GAConfig, rng: np.random.Generator,
           progress: Progress | None = None, mutation: Mutation | None = None,
           track: Track | None = None, initial: Initial | None = None) -> GAResult:
    """Run the GA; ``progress(generation, history_row)`` is called after every generation.

    It stops after ``cfg.generations`` or once ``cfg.max_evaluations`` paths were scored.
    ``mutation`` replaces the fixed mutation (HOM passes its particle-filter mutation);
    ``track(best path)`` adds its columns to every history row; ``initial`` replaces
    :func:`initial_population` (e.g. to start from a given path).
    """
    P = cfg.population
    mutation = mutation or FixedMutation(cfg.p_mutation, cfg.mutation_step * chrom.bounds,
                                         chrom.bounds)
    genes = (initial or initial_population)(chrom, P, cfg.init_spread, rng)
    fit = fitness(chrom.decode(genes))
    evaluations = P
    def row(gen: int) -> dict[str, Any]:
        r = history_row(gen, evaluations, fit)
        if track:
            r.update(track(chrom.decode(genes[int(np.argmax(fit.values))])[0]))
        return r

    history = [row(0)]
    if progress:
        progress(0, history[-1])

    def score(g: Array) -> FitnessResult:
        return fitness(chrom.decode(g))

    n_child = P - cfg.elitism
    n_pairs = (n_child + 1) // 2
    budget = cfg.max_evaluations or float("inf")
    gen = 0
    while gen < cfg.generations and evaluations < budget:
        gen += 1
        elite = np.argsort(-fit.values, kind="stable")[: cfg.elitism]
        pa = tournament(fit.values, n_pairs, cfg.q, rng)
        pb = tournament(fit.values, n_pairs, cfg.q, rng)
        c1, c2 = crossover(genes[pa], genes[pb], cfg.crossover, cfg.p_crossover, rng)
        children = np.concatenate([c1, c2])[:n_child]
        rank = ranks(fit.values)
        parent_rank = np.concatenate([rank[pa], rank[pb]])[:n_child]
        children, child_fit, used = mutation(children, parent_rank, score, rng)
        if child_fit is None:
            child_fit = score(children)
            used += len(children)
        evaluations += used
        genes = np.concatenate([genes[elite], children])
        fit = _concat(_take(fit, elite), child_fit)
        history.append(row(gen))
        if progress:
            progress(gen, history[-1])
    b = int(np.argmax(fit.values))
    return GAResult(genes[b].copy(), chrom.decode(genes[b])[0], fit.row(b), history,
                    evaluations)
