"""Scan-to-submap matching: an evolutionary search over one pose, then Gauss–Newton.

The search maximises ``mean f − w_xy·|Δxy|² − w_θ·Δθ²`` where f is the
likelihood field at the scan's endpoints and Δ the deviation from the
odometry prediction (the motion prior; without it the search slides along
corridors). Genes are the offset (dx, dy, dθ) from the window's centre,
bounded by the window: a problem for the evolutionary core
(:mod:`evoslam.evolve.core`), the same loop and operators as the path
optimisers', with the settings of ``online.search``
(:class:`~evoslam.config.PoseSearchConfig`). Methods (every candidate set
scored in one batch):

- ``hom``: the GA with HOM's particle-filter mutation (thesis chapter 5).
- ``ga``: tournament, uniform crossover, Gaussian mutation, elitism.
- ``rmhc``: random-mutation hill climbing with a batch of mutants per step.
- ``lbgaom``: HOM on points sampled along the scan's extracted lines (fewer,
  cleaner primitives than the raw beams).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba
import numpy as np
from numpy.typing import NDArray

from evoslam.config import PoseSearchConfig
from evoslam.evolve.core import (
    GaussianMutation,
    HOMMutation,
    Loop,
    Mutation,
    hill_climb,
    initial,
    take,
)
from evoslam.evolve.core import evolve as run
from evoslam.fitness.grid import FitnessResult
from evoslam.online.kernels import gauss_newton, score_offsets, score_poses
from evoslam.online.submap import Field

Array = NDArray[np.float64]
TEMPERATURE_FLOOR = 1e-12  # HOM's resampling: near-equal particles draw near-uniformly


@dataclass(frozen=True)
class Search:
    method: str  # hom, ga, rmhc, lbgaom
    population: int
    generations: int
    window: Array  # (3,) half-widths (m, m, rad)
    w_xy: float = 0.0
    w_th: float = 0.0
    ops: PoseSearchConfig = field(default_factory=PoseSearchConfig)


@dataclass(frozen=True)
class Found:
    """The result of one evolutionary search: the best pose, its score, how many candidates
    were scored, and every candidate scored (poses (E, 3), scores (E,))."""

    pose: Array
    score: float
    evaluations: int
    poses: Array
    scores: Array

    def margin(self, cov: Array, min_d2: float, basin: tuple[float, float]) -> float:
        """The best score minus the runner-up's: the best candidate that is another
        explanation of the scan — outside the score's own basin around the best (``basin``:
        m, rad; its neighbours there score nearly as well because the likelihood is smooth)
        and at a squared Mahalanobis distance (under the match's covariance ``cov``) above
        ``min_d2``, so that candidates along a direction the scan does not constrain do
        not count either (inf when there is none)."""
        d = self.poses - self.pose
        d[:, 2] = np.arctan2(np.sin(d[:, 2]), np.cos(d[:, 2]))
        d2 = np.einsum("ij,jk,ik->i", d, np.linalg.inv(cov), d)
        out = (np.hypot(d[:, 0], d[:, 1]) > basin[0]) | (np.abs(d[:, 2]) > basin[1])
        far = (d2 > min_d2) & out
        return float(self.score - self.scores[far].max()) if far.any() else np.inf


def evolve(
    fld: Field,
    points: Array,
    centre: Array,
    prior: Array,
    s: Search,
    rng: np.random.Generator,
    compiled: bool = True,
) -> Found:
    """The best pose of the search around ``centre`` (see :class:`Found`). HOM runs
    compiled (:func:`_compiled_hom`) unless ``compiled`` is False: then the generic core's
    loop runs it (the reference the compiled one is tested against)."""
    P, b, ops = s.population, s.window, s.ops
    archive: list[tuple[Array, Array]] = []  # every candidate scored: poses, scores
    c0 = np.asarray(centre, dtype=np.float64)
    p0 = np.asarray(prior, dtype=np.float64)
    pts = np.ascontiguousarray(points, dtype=np.float64)

    def score(genes: Array) -> FitnessResult:
        poses, f = score_offsets(
            fld.values,
            fld.origin,
            fld.res,
            fld.sigma,
            c0,
            np.ascontiguousarray(genes),
            pts,
            p0,
            float(s.w_xy),
            float(s.w_th),
        )
        archive.append((poses, f))
        return FitnessResult(f)

    genes = initial(P, b, 1.0, rng)  # genome 0: the prediction itself
    if compiled and s.method in ("hom", "lbgaom"):
        return _compiled_hom(fld, pts, c0, p0, s, genes, rng)
    if s.method == "rmhc":
        fit = score(genes)
        j = int(np.argmax(fit.values))
        best, got, evals = hill_climb(
            genes[j : j + 1],
            take(fit, np.array([j])),
            score,
            b,
            budget=P + s.generations * (P - 1),
            batch=P - 1,
            sigma=ops.sigma_rmhc,
            p_gene=1.0,
            rng=rng,
            evaluations=P,
            anneal=ops.anneal,
        )
        gene, value = best[0], float(got.values[0])
    else:
        mutation: Mutation = (
            GaussianMutation(1.0, ops.sigma_ga, b)
            if s.method == "ga"
            else HOMMutation(
                ops.epsilon,
                ops.sigma_min,
                ops.n_mutation,
                ops.tau,
                1.0,
                b,
                floor=TEMPERATURE_FLOOR,
                every_gene=True,
            )
        )
        out = run(genes, score, Loop(P, s.generations, anneal=ops.anneal), mutation, rng)
        gene, value, evals = out.genes[out.best], float(out.fit.values[out.best]), out.evaluations
    return Found(
        centre + gene,
        value,
        evals,
        np.concatenate([a for a, _ in archive]),
        np.concatenate([f for _, f in archive]),
    )


def _compiled_hom(
    fld: Field,
    pts: Array,
    centre: Array,
    prior: Array,
    s: Search,
    genes: Array,
    rng: np.random.Generator,
) -> Found:
    """HOM's search (the loop of :func:`evoslam.evolve.core.evolve` with its defaults —
    elitism 1, 2-tournaments, uniform crossover — and :class:`~evoslam.evolve.core.HOMMutation`
    moving every gene) as one compiled call: a pose search is a few hundred candidates,
    and the generic loop's Python around them was most of the front-end's time. Every
    random number is drawn here, from ``rng``, before the call."""
    P, G, ops = s.population, s.generations, s.ops
    n_child = P - 1
    n_pairs = (n_child + 1) // 2
    K = ops.n_mutation
    entrants = rng.integers(0, P, size=(G, 2, n_pairs, 2))
    swap = rng.random((G, n_pairs, 3))
    normal = rng.normal(size=(G, n_child, K, 3))
    pick = rng.random((G, n_child))
    gene, value, poses, scores = _hom(
        fld.values,
        fld.origin,
        fld.res,
        fld.sigma,
        centre,
        pts,
        prior,
        float(s.w_xy),
        float(s.w_th),
        np.asarray(s.window, dtype=np.float64),
        np.ascontiguousarray(genes),
        ops.epsilon,
        ops.sigma_min,
        ops.tau,
        TEMPERATURE_FLOOR,
        ops.anneal,
        entrants,
        swap,
        normal,
        pick,
    )
    return Found(centre + gene, float(value), len(scores), poses, scores)


@numba.njit(cache=True, nogil=True)
def _crossover(genes, fit, rank, entrants, swap):
    """One generation's children of :func:`_hom`: each pair of parents the better of two
    entrants each (``entrants`` (2, pairs, 2)), their genes swapped where ``swap`` < 0.5;
    with each child's parent's rank."""
    n_pairs = entrants.shape[1]
    children = np.empty((2 * n_pairs, 3))
    parent_rank = np.empty(2 * n_pairs)
    for i in range(n_pairs):
        a = entrants[0, i, 0]
        if fit[entrants[0, i, 1]] > fit[a]:
            a = entrants[0, i, 1]
        b = entrants[1, i, 0]
        if fit[entrants[1, i, 1]] > fit[b]:
            b = entrants[1, i, 1]
        for j in range(3):
            x = swap[i, j] < 0.5
            children[i, j] = genes[b, j] if x else genes[a, j]
            children[n_pairs + i, j] = genes[a, j] if x else genes[b, j]
        parent_rank[i] = rank[a]
        parent_rank[n_pairs + i] = rank[b]
    return children, parent_rank


@numba.njit(cache=True, nogil=True)
def _draw(row, tau, floor, u01):
    """Which of one child's particles (their scores ``row``) it keeps: drawn with weights
    exp((F − F_max)/T), T = tau · their spread + floor, by ``u01`` on the weights'
    cumulative sum; uniformly when T is not positive (all equal, or a NaN)."""
    K = row.shape[0]
    mean = row.mean()
    T = tau * np.sqrt(((row - mean) ** 2).mean()) + floor
    if not T > 0:
        return min(int(u01 * K), K - 1)
    top = row.max()
    w = np.empty(K)
    for k in range(K):
        w[k] = math.exp((row[k] - top) / T)
    u = u01 * w.sum()
    c = 0.0
    for k in range(K):
        c += w[k]
        if c > u:
            return k
    return K - 1


@numba.njit(cache=True, nogil=True)
def _hom(
    field,
    origin,
    res,
    sigma,
    centre,
    pts,
    prior,
    w_xy,
    w_th,
    bounds,
    genes,
    epsilon,
    sigma_min,
    tau,
    floor,
    anneal,
    entrants,
    swap,
    normal,
    pick,
):
    """The generations of :func:`_compiled_hom`; returns the best gene, its score and every
    candidate scored (poses, scores)."""
    P = genes.shape[0]
    G = entrants.shape[0]
    n_child = P - 1
    K = normal.shape[2]
    E = P + G * n_child * K
    poses = np.empty((E, 3))
    scores = np.empty(E)
    got, fit = score_offsets(field, origin, res, sigma, centre, genes, pts, prior, w_xy, w_th)
    poses[:P] = got
    scores[:P] = fit
    used = P
    genes = genes.copy()
    for g in range(G):
        scale = 1.0 - anneal * g / max(G - 1, 1) if anneal != 0.0 else 1.0
        elite = int(np.argmax(fit))
        order = np.argsort(fit, kind="mergesort")
        rank = np.empty(P)
        for i in range(P):
            rank[order[i]] = i / max(P - 1, 1)
        children, parent_rank = _crossover(genes, fit, rank, entrants[g], swap[g])
        batch = np.empty((n_child * K, 3))
        for i in range(n_child):
            spread = epsilon * (1.0 - parent_rank[i]) + sigma_min
            for k in range(K):
                for j in range(3):
                    v = children[i, j] + normal[g, i, k, j] * (spread * bounds[j] * scale)
                    batch[i * K + k, j] = min(max(v, -bounds[j]), bounds[j])
        got, f = score_offsets(field, origin, res, sigma, centre, batch, pts, prior, w_xy, w_th)
        poses[used : used + n_child * K] = got
        scores[used : used + n_child * K] = f
        used += n_child * K
        new_genes = np.empty((P, 3))
        new_fit = np.empty(P)
        new_genes[0] = genes[elite]
        new_fit[0] = fit[elite]
        for i in range(n_child):
            at = i * K + _draw(f[i * K : (i + 1) * K], tau, floor, pick[g, i])
            new_genes[1 + i] = batch[at]
            new_fit[1 + i] = f[at]
        genes, fit = new_genes, new_fit
    best = int(np.argmax(fit))
    return genes[best].copy(), fit[best], poses, scores


def match(
    fld: Field,
    points: Array,
    centre: Array,
    prior: Array,
    s: Search,
    rng: np.random.Generator,
    iterations: int,
    refine_field: Field | None = None,
) -> tuple[Array, float, Found]:
    """Evolutionary search around ``centre`` then local refinement; (pose, mean f, search)."""
    found = evolve(fld, points, centre, prior, s, rng)
    stages = [fld] if refine_field is None else [fld, refine_field]  # coarse to fine
    pose, like = refine(stages, points, found.pose, prior, s.w_xy, s.w_th, iterations)
    return pose, like, found


def refine(
    stages: list[Field],
    points: Array,
    pose: Array,
    prior: Array,
    w_xy: float,
    w_th: float,
    iterations: int,
) -> tuple[Array, float]:
    """Gauss–Newton on each field in turn (coarse to fine); (pose, mean f on the last)."""
    for f in stages if iterations > 0 else []:
        pose, _ = gauss_newton(
            f, pose, points, prior=prior, w_xy=w_xy, w_th=w_th, iterations=iterations
        )
    rf = stages[-1]
    like = float(score_poses(rf.values, rf.origin, rf.res, rf.sigma, pose[None], points)[0])
    return pose, like
