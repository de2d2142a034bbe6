"""HOM: the GA with a particle-filter mutation (thesis chapter 5).

Instead of adding a fixed value to a random gene, the mutation runs one
particle-filter step around the selected individual:

1. its rank r ∈ [0, 1] (1 = best of the generation) sets the spread
   σ = (ε·(1 − r) + σ_min) · bound per gene — poor individuals explore widely,
   good ones refine;
2. ``n_mutation`` particles are drawn around it and scored in one batch with
   every other mutated individual's particles. A particle moves a *drift
   window* (share ``p_window``): one common offset per gene kind over a run of
   w consecutive segments from a random point (w log-uniform up to ``window``
   of the path), the way odometry drifts; a share ``fine_share`` of the particles
   (half by default) divide their spread by w^``window_scale`` (fine drifts), the
   others keep it (large ones). Otherwise the genes chosen with ``p_mutation`` move
   independently;
3. one particle is drawn with weights w ∝ exp((F − F_max) / τ), τ = ``tau`` ×
   the particles' fitness std, and replaces the individual.

Every particle scored counts as an evaluation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from evoslam.config import ESConfig, GAConfig, HOMConfig
from evoslam.evolve.baselines import budget_of, keep_best
from evoslam.evolve.chromosome import PathChromosome
from evoslam.evolve.es import SepCMA
from evoslam.evolve.ga import Fitness, GAResult, Progress, Track, history_row
from evoslam.fitness import FitnessResult

Array = NDArray[np.float64]


def spread(rank: Array, bounds: Array, cfg: HOMConfig) -> Array:
    """Per-gene σ (n, G) of particles around individuals of rank ``rank`` (n,)."""
    return (cfg.epsilon * (1.0 - rank)[:, None] + cfg.sigma_min) * bounds[None, :]


def resample_one(values: Array, tau: float, rng: np.random.Generator) -> int:
    """Index drawn with weights ∝ exp((F − F_max)/τ), τ in units of the values' std."""
    scale = tau * float(np.std(values))
    if scale <= 0:
        return int(rng.integers(len(values)))
    w = np.exp((values - values.max()) / scale)
    return int(rng.choice(len(values), p=w / w.sum()))


def drift_windows(n: int, S: int, window: float, rng: np.random.Generator
                  ) -> tuple[NDArray[np.intp], NDArray[np.bool_]]:
    """``n`` runs of consecutive segments out of ``S``: lengths w (n,), log-uniform from 1 to
    ``window`` × S (drifts at every scale), from uniform start points; and their masks (n, S)."""
    top = max(1.0, window * S)
    w = np.minimum(np.exp(rng.uniform(0, np.log(top + 1), n)).astype(int), S)
    w = np.maximum(w, 1)
    start = rng.integers(0, S - w + 1)
    seg = np.arange(S)[None, :]
    return w, (seg >= start[:, None]) & (seg < (start + w)[:, None])


def drift_particles(n: int, S: int, spread: Array, cfg: HOMConfig, rng: np.random.Generator
                    ) -> Array:
    """Offsets (n, 2S) in units of the gene bounds: each moves one drift window by one
    common offset per gene kind, N(0, spread²) (``spread`` (n,)); fine ones (by coin,
    ``fine_share``) divide it by w^``window_scale``."""
    w, in_win = drift_windows(n, S, cfg.window, rng)
    fine = rng.random(n) < cfg.fine_share
    scale = spread * np.where(fine, w.astype(float) ** -cfg.window_scale, 1.0)
    common = rng.normal(size=(n, 1, 2)) * scale[:, None, None]
    return (np.broadcast_to(common, (n, S, 2)).reshape(n, 2 * S)
            * np.repeat(in_win, 2, axis=1))


@dataclass
class HOMMutation:
    cfg: HOMConfig
    p: float  # p_mutation: probability that a gene takes part in the mutation
    bounds: Array

    def __call__(self, children: Array, parent_rank: Array, score: Fitness,
                 rng: np.random.Generator) -> tuple[Array, FitnessResult, int]:
        n, G = children.shape
        K = self.cfg.n_mutation
        chosen = rng.random((n, G)) < self.p  # scattered genes
        drift = np.zeros(n, dtype=bool)
        w = np.ones(n, dtype=np.intp)
        if self.cfg.window > 0:
            w, in_win = drift_windows(n, G // 2, self.cfg.window, rng)
            drift = rng.random(n) < self.cfg.p_window
            chosen = np.where(drift[:, None], np.repeat(in_win, 2, axis=1), chosen)
        mask = chosen & (rng.random(n) < self.cfg.p_individual)[:, None]
        idx = np.flatnonzero(mask.any(axis=1))
        sigma = spread(parent_rank[idx], self.bounds, self.cfg)
        raw = rng.normal(size=(len(idx), K, G))
        shrink = np.ones((len(idx), K))
        if drift.any():
            # a common offset over w segments adds up w times: divide by w^a, a = window_scale
            # the others (by coin, 1 − fine_share) keep the per-segment spread: large drifts
            # stay reachable while the fine ones refine
            a = self.cfg.window_scale * (rng.random((len(idx), K)) < self.cfg.fine_share)
            shrink = np.where(drift[idx][:, None], w[idx][:, None].astype(float) ** -a, 1.0)
            # drift particles: one offset per particle and gene kind over the window
            common = rng.normal(size=(len(idx), K, 1, 2))
            common = np.broadcast_to(common, (len(idx), K, G // 2, 2)).reshape(len(idx), K, G)
            raw = np.where(drift[idx][:, None, None], common, raw)
        noise = raw * sigma[:, None, :] * shrink[:, :, None] * mask[idx][:, None, :]
        particles = np.clip(children[idx][:, None, :] + noise, -self.bounds, self.bounds)
        if self.cfg.keep_parent:
            particles[:, 0] = children[idx]
        rest = np.setdiff1d(np.arange(n), idx)
        # one batched call: every particle of every mutated child, then the unmutated children
        batch = np.concatenate([particles.reshape(-1, G), children[rest]])
        fit = score(batch)
        vals = fit.values[: len(idx) * K].reshape(len(idx), K)
        pick = np.arange(n)  # row of each child's chosen genome in ``batch``
        pick[rest] = len(idx) * K + np.arange(len(rest))
        for j, i in enumerate(idx):
            pick[i] = j * K + resample_one(vals[j], self.cfg.tau, rng)
        out = FitnessResult(fit.values[pick], {k: v[pick] for k, v in fit.terms.items()})
        return batch[pick], out, len(batch)


def run_hom_mean(chrom: PathChromosome, fitness: Fitness, ga: GAConfig, cfg: HOMConfig,
                 es_cfg: ESConfig, rng: np.random.Generator, progress: Progress | None = None,
                 track: Track | None = None) -> GAResult:
    """HOM around one recombined mean path instead of a GA population (``hom.search = "mean"``).

    Each iteration draws λ = ``es.offspring`` particles around the mean path: a share
    ``hom.inject`` are HOM's drift particles, the rest Gaussian ones of the separable CMA-ES.
    The mean's rank r among the previous iteration's particles (1: fitter than all; 0 at the
    start) sets the drift spread ε·(1 − r) + σ_min, as a parent's rank does in the GA search.
    All λ particles and the mean are scored in one batch, and the mean moves to the weighted
    mean of the best half.
    Every scored path is an evaluation; the result is the best path scored.
    """
    S = chrom.n_segments
    es = SepCMA(chrom.n_genes, es_cfg.offspring, es_cfg.step)
    k = round(cfg.inject * es.lam)
    budget = budget_of(ga)
    best_x = es.mean[None].copy()
    best = fitness(chrom.decode(best_x * chrom.bounds))
    evals, it, rank = 1, 0, 0.0
    history: list[dict] = []
    injected = np.arange(es.lam) < k  # the first k offspring are drift particles

    def log() -> None:
        history.append(history_row(it, evals, best))
        if track:
            history[-1].update(track(chrom.decode(best_x * chrom.bounds)[0]))
        if progress:
            progress(it, history[-1])

    log()
    while evals + es.lam + 1 <= budget:
        it += 1
        x = es.ask(rng)
        spread = np.full(k, cfg.epsilon * (1.0 - rank) + cfg.sigma_min)
        x[:k] = np.clip(es.mean + drift_particles(k, S, spread, cfg, rng), -1.0, 1.0)
        batch = np.concatenate([x, es.mean[None]])
        fit = fitness(chrom.decode(batch * chrom.bounds))
        evals += len(batch)
        best_x, best = keep_best(best_x, best, batch, fit)
        rank = float(np.mean(fit.values[:-1] < fit.values[-1]))
        es.tell(x, fit.values[:-1], injected)
        log()
    return GAResult(best_x[0] * chrom.bounds, chrom.decode(best_x * chrom.bounds)[0],
                    best.row(0), history, evals)
