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

Every particle scored counts as an evaluation. The mutation itself is the evolutionary
core's (:class:`evoslam.evolve.core.HOMMutation`, which the online pose matcher uses too);
this module adds what is the path's own: the drift windows, plugged in as a proposal, and
HOM around one mean path (:func:`run_hom_mean`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from evoslam.config import ESConfig, HOMConfig
from evoslam.evolve.baselines import keep_best
from evoslam.evolve.chromosome import PathChromosome
from evoslam.evolve.core import HOMMutation
from evoslam.evolve.es import SepCMA
from evoslam.evolve.ga import Fitness, GAResult, Progress, Track, history_row

Array = NDArray[np.float64]


def drift_windows(
    n: int, S: int, window: float, rng: np.random.Generator
) -> tuple[NDArray[np.intp], NDArray[np.bool_]]:
    """``n`` runs of consecutive segments out of ``S``: lengths w (n,), log-uniform from 1 to
    ``window`` × S (drifts at every scale), from uniform start points; and their masks (n, S)."""
    top = max(1.0, window * S)
    w = np.minimum(np.exp(rng.uniform(0, np.log(top + 1), n)).astype(int), S)
    w = np.maximum(w, 1)
    start = rng.integers(0, S - w + 1)
    seg = np.arange(S)[None, :]
    return w, (seg >= start[:, None]) & (seg < (start + w)[:, None])


@dataclass
class DriftWindows:
    """The path's own proposal inside HOM's mutation (:class:`~evoslam.evolve.core.Proposal`):
    a share ``cfg.p_window`` of the children move a drift window (:func:`drift_windows`) by
    one common offset per gene kind; a share ``cfg.fine_share`` of those particles divide
    their spread by w^``window_scale`` (a common offset over w segments adds up w times)."""

    cfg: HOMConfig
    segments: int

    def choose(
        self, chosen: NDArray[np.bool_], rng: np.random.Generator
    ) -> tuple[NDArray[np.bool_], NDArray[np.bool_], NDArray[np.intp]]:
        n = len(chosen)
        w, in_win = drift_windows(n, self.segments, self.cfg.window, rng)
        drift = rng.random(n) < self.cfg.p_window
        return np.where(drift[:, None], np.repeat(in_win, 2, axis=1), chosen), drift, w

    def fine(self, w: NDArray[np.intp], shape: tuple[int, ...], rng: np.random.Generator) -> Array:
        """Spread factors (``shape``, broadcast against ``w``): w^−window_scale for the fine
        particles (by coin), 1 for the others (large drifts stay reachable)."""
        coin = rng.random(shape) < self.cfg.fine_share
        return np.where(coin, w.astype(float) ** -self.cfg.window_scale, 1.0)

    def particles(
        self, raw: Array, taken: NDArray[np.bool_], size: NDArray[np.intp], rng: np.random.Generator
    ) -> tuple[Array, Array]:
        m, K, _ = raw.shape
        shrink = np.where(taken[:, None], self.fine(size[:, None], (m, K), rng), 1.0)
        common = over_segments(rng.normal(size=(m, K, 1, 2)), self.segments)
        return np.where(taken[:, None, None], common, raw), shrink


def over_segments(common: Array, S: int) -> Array:
    """One offset per gene kind (..., 1, 2) repeated over ``S`` segments (..., 2S)."""
    lead = common.shape[:-2]
    return np.broadcast_to(common, (*lead, S, 2)).reshape(*lead, 2 * S)


def hom_mutation(cfg: HOMConfig, p: float, bounds: Array) -> HOMMutation:
    """HOM's mutation over path genes (2 per segment), with the drift windows when
    ``cfg.window`` > 0."""
    drift = DriftWindows(cfg, len(bounds) // 2) if cfg.window > 0 else None
    return HOMMutation(
        cfg.epsilon,
        cfg.sigma_min,
        cfg.n_mutation,
        cfg.tau,
        p,
        bounds,
        cfg.keep_parent,
        cfg.p_individual,
        drift,
    )


def drift_particles(
    n: int, S: int, spread: Array, cfg: HOMConfig, rng: np.random.Generator
) -> Array:
    """Offsets (n, 2S) in units of the gene bounds: each moves one drift window by one
    common offset per gene kind, N(0, spread²) (``spread`` (n,)); fine ones (by coin,
    ``fine_share``) divide it by w^``window_scale``."""
    windows = DriftWindows(cfg, S)
    w, in_win = drift_windows(n, S, cfg.window, rng)
    scale = spread * windows.fine(w, (n,), rng)
    common = rng.normal(size=(n, 1, 2)) * scale[:, None, None]
    return over_segments(common, S) * np.repeat(in_win, 2, axis=1)


def run_hom_mean(
    chrom: PathChromosome,
    fitness: Fitness,
    budget: int,
    cfg: HOMConfig,
    es_cfg: ESConfig,
    rng: np.random.Generator,
    progress: Progress | None = None,
    track: Track | None = None,
) -> GAResult:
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
    return GAResult(
        best_x[0] * chrom.bounds,
        chrom.decode(best_x * chrom.bounds)[0],
        best.row(0),
        history,
        evals,
    )
