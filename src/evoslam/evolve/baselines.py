"""Baselines over the same path chromosome, fitness and evaluation budget as the GA and HOM.

- :func:`run_rmhc`: random-mutation hill climbing, as BreezySLAM/CoreSLAM search
  poses: mutate the current path, keep the mutant when it is at least as fit.
  Mutants are scored ``batch`` at a time (one vectorised call).
- :func:`run_pf`: a plain particle filter over the path, segment by segment:
  predict the segment's corrections with the odometry noise model, weight the
  particles by the fitness of the path so far, resample systematically.
- :func:`run_de`: differential evolution, DE/rand/1/bin (Moreno et al. 2009).
- :func:`run_es`: separable CMA-ES (Ros & Hansen 2008, :mod:`evoslam.evolve.es`): one
  mean path, λ Gaussian offspring around it, the mean moves to the weighted mean of the best
  half, with cumulative step-size control and a per-gene (diagonal) covariance.

Each returns a :class:`~evoslam.evolve.ga.GAResult` whose history has one row
per iteration and counts every scored path.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from evoslam.config import DEConfig, ESConfig, GAConfig, PFConfig, RMHCConfig
from evoslam.evolve.chromosome import PathChromosome
from evoslam.evolve.core import hill_climb
from evoslam.evolve.es import SepCMA
from evoslam.evolve.ga import Fitness, GAResult, Progress, history_row, initial_population
from evoslam.fitness.grid import FitnessResult, PathFitness

Array = NDArray[np.float64]


def _result(
    chrom: PathChromosome, genes: Array, fit: FitnessResult, history: list[dict], evaluations: int
) -> GAResult:
    b = int(np.argmax(fit.values))
    return GAResult(genes[b].copy(), chrom.decode(genes[b])[0], fit.row(b), history, evaluations)


def _log(
    history: list[dict], progress: Progress | None, it: int, evals: int, fit: FitnessResult
) -> None:
    history.append(history_row(it, evals, fit))
    if progress:
        progress(it, history[-1])


def run_rmhc(
    chrom: PathChromosome,
    fitness: Fitness,
    budget: int,
    cfg: RMHCConfig,
    rng: np.random.Generator,
    progress: Progress | None = None,
) -> GAResult:
    """The core's hill climber (:func:`evoslam.evolve.core.hill_climb`) from raw odometry."""
    current = np.zeros((1, chrom.n_genes))  # raw odometry
    cur_fit = fitness(chrom.decode(current))
    history: list[dict] = []
    _log(history, progress, 0, 1, cur_fit)

    def log(it: int, evals: int, genes: Array, fit: FitnessResult) -> None:
        _log(history, progress, it, evals, fit)

    current, cur_fit, evals = hill_climb(
        current,
        cur_fit,
        lambda g: fitness(chrom.decode(g)),
        chrom.bounds,
        budget=budget,
        batch=cfg.batch,
        sigma=cfg.sigma,
        p_gene=cfg.p_gene,
        rng=rng,
        on_step=log,
    )
    return _result(chrom, current, cur_fit, history, evals)


def systematic_resample(weights: Array, rng: np.random.Generator) -> NDArray[np.intp]:
    """Systematic resampling: N indices from normalised ``weights`` with one random offset."""
    n = len(weights)
    positions = (rng.random() + np.arange(n)) / n
    cum = np.cumsum(weights / weights.sum())
    cum[-1] = 1.0
    return np.searchsorted(cum, positions)


def run_pf(
    chrom: PathChromosome,
    fitness: PathFitness,
    budget: int,
    cfg: PFConfig,
    rng: np.random.Generator,
    progress: Progress | None = None,
) -> GAResult:
    """Sequential importance resampling over the path's segments.

    Each step costs ``particles`` evaluations of the partial path plus one of
    raw odometry's partial path (Layer 2's f1 reference for that prefix).
    """
    S = chrom.n_segments
    N = cfg.particles or max(2, budget // S - 1)
    # scans covered once segment s is placed: its last step's end
    last_scan = np.searchsorted(chrom.segment, np.arange(S), side="right")
    genes = np.zeros((N, chrom.n_genes))
    sigma = cfg.sigma * chrom.bounds
    history: list[dict] = []
    evals = 0
    odom = chrom.decode(np.zeros(chrom.n_genes))
    for s in range(S):
        sl = slice(2 * s, 2 * s + 2)
        genes[:, sl] = np.clip(
            rng.normal(size=(N, 2)) * sigma[sl], -chrom.bounds[sl], chrom.bounds[sl]
        )
        upto = int(last_scan[s]) + 1
        ref = fitness(odom, upto=upto).terms["F1"][0]
        fit = fitness(chrom.decode(genes), upto=upto, reference=ref)
        evals += N + 1
        _log(history, progress, s + 1, evals, fit)
        if s < S - 1:
            scale = cfg.tau * float(np.std(fit.values))
            w = np.exp((fit.values - fit.values.max()) / scale) if scale > 0 else np.ones(N)
            genes = genes[systematic_resample(w, rng)]
    return _result(chrom, genes, fit, history, evals)


def run_de(
    chrom: PathChromosome,
    fitness: Fitness,
    budget: int,
    ga: GAConfig,
    cfg: DEConfig,
    rng: np.random.Generator,
    progress: Progress | None = None,
) -> GAResult:
    P = ga.population
    pop = initial_population(chrom, P, ga.init_spread, rng)
    fit = fitness(chrom.decode(pop))
    evals, it = P, 0
    history: list[dict] = []
    _log(history, progress, 0, evals, fit)
    G = chrom.n_genes
    while evals < budget:
        it += 1
        # three distinct partners per target, none equal to it
        r = np.argsort(rng.random((P, P)) + np.eye(P) * 2.0, axis=1)[:, :3]
        mutant = np.clip(
            pop[r[:, 0]] + cfg.F * (pop[r[:, 1]] - pop[r[:, 2]]), -chrom.bounds, chrom.bounds
        )
        cross = rng.random((P, G)) < cfg.CR
        cross[np.arange(P), rng.integers(0, G, P)] = True
        trial = np.where(cross, mutant, pop)
        tf = fitness(chrom.decode(trial))
        evals += P
        better = tf.values >= fit.values
        pop[better] = trial[better]
        fit = FitnessResult(
            np.where(better, tf.values, fit.values),
            {k: np.where(better, tf.terms[k], v) for k, v in fit.terms.items()},
        )
        _log(history, progress, it, evals, fit)
    return _result(chrom, pop, fit, history, evals)


def run_es(
    chrom: PathChromosome,
    fitness: Fitness,
    budget: int,
    cfg: ESConfig,
    rng: np.random.Generator,
    progress: Progress | None = None,
) -> GAResult:
    """sep-CMA-ES (:class:`~evoslam.evolve.es.SepCMA`) from raw odometry, in genes divided by
    their bounds; the best path ever scored is the result (the ES has no elitism)."""
    es = SepCMA(chrom.n_genes, cfg.offspring, cfg.step)
    best_x = es.mean[None].copy()
    best = fitness(chrom.decode(best_x * chrom.bounds))
    evals, it = 1, 0
    history: list[dict] = []
    _log(history, progress, 0, evals, best)
    while evals < budget:
        it += 1
        k = min(es.lam, budget - evals)
        x = es.ask(rng, k)
        fit = fitness(chrom.decode(x * chrom.bounds))
        evals += k
        best_x, best = keep_best(best_x, best, x, fit)
        _log(history, progress, it, evals, best)
        if k < es.lam:
            break  # the budget ended mid-iteration: no update from a partial sample
        es.tell(x, fit.values)
    return _result(chrom, best_x * chrom.bounds, best, history, evals)


def keep_best(
    best_x: Array, best: FitnessResult, x: Array, fit: FitnessResult
) -> tuple[Array, FitnessResult]:
    """The better of the best so far (one row) and the best row of a new batch."""
    b = int(np.argmax(fit.values))
    if fit.values[b] > best.values[0]:
        return x[b : b + 1].copy(), FitnessResult(
            fit.values[b : b + 1], {k: v[b : b + 1] for k, v in fit.terms.items()}
        )
    return best_x, best
