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

from dataclasses import dataclass, field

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
from evoslam.fitness import FitnessResult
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
    fld: Field, points: Array, centre: Array, prior: Array, s: Search, rng: np.random.Generator
) -> Found:
    """The best pose of the search around ``centre`` (see :class:`Found`)."""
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
    if s.method == "rmhc":
        fit = score(genes)
        j = int(np.argmax(fit.values))
        best, got, evals = hill_climb(
            genes[j : j + 1],
            take(fit, np.array([j])),
            score,
            b,
            P + s.generations * (P - 1),
            P - 1,
            ops.sigma_rmhc,
            1.0,
            rng,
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
            f.values, f.origin, f.res, f.sigma, pose, points, prior, w_xy, w_th, iterations
        )
    rf = stages[-1]
    like = float(score_poses(rf.values, rf.origin, rf.res, rf.sigma, pose[None], points)[0])
    return pose, like
