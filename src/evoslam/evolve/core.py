"""The evolutionary core: one generation loop, one hill climber and their mutations.

The thesis' searches — the GA, HOM and hill climbing — run here for every *problem*: genes
in [−bounds, bounds] (G,) and a batched score of genomes (n, G) →
:class:`~evoslam.fitness.grid.FitnessResult` (higher is better). The path optimisers hand it
paths (a genome is a whole path's corrections: :mod:`evoslam.evolve.ga`,
:mod:`evoslam.evolve.hom`, RMHC in :mod:`evoslam.evolve.baselines`), the online matcher
poses (a genome is one pose's offset from its prediction: :mod:`evoslam.online.matcher`).
The baselines that are not evolutionary in the thesis' sense (PF, DE, CMA-ES and HOM around
one mean path) keep their own loops over the same problems.

- :func:`evolve`: the GA of the thesis (chapter 4): elitism, q-tournament selection,
  crossover, a mutation; only new genomes are scored, each counts as an evaluation.
- Mutations: :class:`FixedMutation` (±step, the thesis' common one),
  :class:`GaussianMutation`, and :class:`HOMMutation`, chapter 5's particle-filter
  mutation (a child's particles spread by its parent's rank, one drawn by weight). A
  problem plugs its own proposals into HOM (:class:`Proposal`: the path's drift windows).
- :func:`hill_climb`: random-mutation hill climbing with a batch of mutants per step.

``anneal`` (the pose matcher's): the mutation's spread shrinks linearly over the run, to
1 − anneal of itself at the last generation; 0 keeps it (the path optimisers).
All randomness comes from the ``numpy.random.Generator`` passed in.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from evoslam.evolve.operators import crossover, fixed_mutation, tournament
from evoslam.fitness.grid import FitnessResult

Array = NDArray[np.float64]
Score = Callable[[Array], FitnessResult]
OnGeneration = Callable[[int, int, Array, FitnessResult], None]  # gen, evaluations, genes, fit


class Mutation(Protocol):
    """Mutates children into a new array (the input is not changed); may score them itself.

    ``parent_rank`` (n,): each child's first parent's rank in [0, 1] (1 = best); ``scale``:
    this generation's share of the spread (``anneal``). Returns the new genes, their fitness
    (or None: the loop scores them) and the number of genomes it scored.
    """

    def __call__(
        self,
        children: Array,
        parent_rank: Array,
        score: Score,
        rng: np.random.Generator,
        scale: float = 1.0,
    ) -> tuple[Array, FitnessResult | None, int]: ...


@dataclass
class FixedMutation:
    """Each gene with probability p gets ±step (the thesis' common mutation), clipped."""

    p: float
    step: Array
    bounds: Array

    def __call__(
        self,
        children: Array,
        parent_rank: Array,
        score: Score,
        rng: np.random.Generator,
        scale: float = 1.0,
    ) -> tuple[Array, FitnessResult | None, int]:
        out, _ = fixed_mutation(children, self.p, self.step * scale, self.bounds, rng)
        return out, None, 0


@dataclass
class GaussianMutation:
    """Each gene with probability p gets N(0, (sigma · bound)²), clipped."""

    p: float
    sigma: float
    bounds: Array

    def __call__(
        self,
        children: Array,
        parent_rank: Array,
        score: Score,
        rng: np.random.Generator,
        scale: float = 1.0,
    ) -> tuple[Array, FitnessResult | None, int]:
        mask = rng.random(children.shape) < self.p
        step = rng.normal(size=children.shape) * (self.sigma * scale) * self.bounds
        return np.clip(children + mask * step, -self.bounds, self.bounds), None, 0


class Proposal(Protocol):
    """A problem's own moves inside HOM's mutation (the path's drift windows)."""

    def choose(
        self, chosen: NDArray[np.bool_], rng: np.random.Generator
    ) -> tuple[NDArray[np.bool_], NDArray[np.bool_], NDArray[np.intp]]:
        """From the genes picked at random (n, G): the genes each child's particles move,
        which children take this proposal (n,), and a size per child (n,)."""
        ...

    def particles(
        self, raw: Array, taken: NDArray[np.bool_], size: NDArray[np.intp], rng: np.random.Generator
    ) -> tuple[Array, Array]:
        """The particles' unit noise (m, K, G) of the mutated children (``taken``, ``size``:
        theirs) and a spread factor per particle (m, K)."""
        ...


def spread(rank: Array, bounds: Array, epsilon: float, sigma_min: float) -> Array:
    """HOM's per-gene σ (n, G) of particles around individuals of rank ``rank`` (n,):
    (ε·(1 − r) + σ_min) · bound — poor individuals explore widely, good ones refine."""
    return (epsilon * (1.0 - rank)[:, None] + sigma_min) * bounds[None, :]


def resample(
    values: Array, tau: float, rng: np.random.Generator, floor: float = 0.0
) -> NDArray[np.intp]:
    """One index per row of ``values`` (m, K), drawn with weights ∝ exp((F − F_max)/T),
    T = ``tau`` × the row's std + ``floor``; a uniform draw where T is not positive (a flat
    row, or a NaN). The same draws as one :func:`resample_one` per row, in order: the
    uniform numbers of consecutive weighted rows are drawn in one call."""
    m, K = values.shape
    with np.errstate(invalid="ignore", divide="ignore"):  # -inf or NaN: no weights
        scale = tau * values.std(axis=1) + floor
        w = np.exp((values - values.max(axis=1, keepdims=True)) / scale[:, None])
        cdf = np.cumsum(w / w.sum(axis=1, keepdims=True), axis=1)
        cdf /= cdf[:, -1:]
    out = np.empty(m, dtype=np.intp)
    start = 0
    for j in [*np.flatnonzero(~(scale > 0)), m]:
        if j > start:  # rows start..j-1: one uniform number each, as rng.choice draws it
            u = rng.random(j - start)
            out[start:j] = np.minimum((cdf[start:j] <= u[:, None]).sum(axis=1), K - 1)
        if j < m:
            out[j] = int(rng.integers(K))
        start = j + 1
    return out


def resample_one(values: Array, tau: float, rng: np.random.Generator, floor: float = 0.0) -> int:
    """Index drawn with weights ∝ exp((F − F_max)/T), T = ``tau`` × the values' std +
    ``floor`` (a uniform draw when T is 0)."""
    with np.errstate(invalid="ignore"):
        scale = tau * float(np.std(values)) + floor
    if not scale > 0:  # flat, or a NaN / infinite score: no weights
        return int(rng.integers(len(values)))
    w = np.exp((values - values.max()) / scale)
    return int(rng.choice(len(values), p=w / w.sum()))


@dataclass
class HOMMutation:
    """HOM's particle-filter mutation (thesis chapter 5).

    A child is mutated with probability ``p_individual``, its genes each with ``p`` (or as
    the ``proposal`` chooses). Its ``n_mutation`` particles spread by its parent's rank
    (:func:`spread`), are scored in one batch with every other child's, and one of them,
    drawn by weight (:func:`resample`), replaces it. Every particle scored counts.
    """

    epsilon: float
    sigma_min: float
    n_mutation: int
    tau: float
    p: float
    bounds: Array
    keep_parent: bool = False  # the unmutated child is particle 0
    p_individual: float = 1.0
    proposal: Proposal | None = None
    floor: float = 0.0  # added to the resampling temperature: particles equal but for
    # rounding then draw near-uniformly (the pose search's 1e-12), 0: the thesis' HOM
    every_gene: bool = False  # every gene of every child moves (p, p_individual unused)

    def __call__(
        self,
        children: Array,
        parent_rank: Array,
        score: Score,
        rng: np.random.Generator,
        scale: float = 1.0,
    ) -> tuple[Array, FitnessResult, int]:
        n, G = children.shape
        K = self.n_mutation
        # the pose search: nothing to choose, so nothing drawn for it, and none of the general
        # path's indexing (measured 15 % of a pose search when it went through it)
        if self.every_gene:
            assert self.proposal is None, "a proposal chooses genes: not with every_gene"
            sigma = spread(parent_rank, self.bounds, self.epsilon, self.sigma_min) * scale
            noise = rng.normal(size=(n, K, G)) * sigma[:, None, :]
            batch = np.clip(children[:, None, :] + noise, -self.bounds, self.bounds)
            if self.keep_parent:
                batch[:, 0] = children
            batch = batch.reshape(-1, G)
            fit = score(batch)
            pick = np.arange(n) * K + resample(fit.values.reshape(n, K), self.tau, rng, self.floor)
            return batch[pick], take(fit, pick), len(batch)
        chosen = rng.random((n, G)) < self.p
        taken = np.zeros(n, dtype=bool)
        size = np.ones(n, dtype=np.intp)
        if self.proposal is not None:
            chosen, taken, size = self.proposal.choose(chosen, rng)
        mask = chosen & (rng.random(n) < self.p_individual)[:, None]
        idx = np.flatnonzero(mask.any(axis=1))
        sigma = spread(parent_rank[idx], self.bounds, self.epsilon, self.sigma_min) * scale
        raw = rng.normal(size=(len(idx), K, G))
        shrink = np.ones((len(idx), K))
        if self.proposal is not None and taken.any():
            raw, shrink = self.proposal.particles(raw, taken[idx], size[idx], rng)
        noise = raw * sigma[:, None, :] * shrink[:, :, None] * mask[idx][:, None, :]
        particles = np.clip(children[idx][:, None, :] + noise, -self.bounds, self.bounds)
        if self.keep_parent:
            particles[:, 0] = children[idx]
        rest = np.setdiff1d(np.arange(n), idx) if len(idx) < n else np.zeros(0, dtype=np.intp)
        # one batched call: every particle of every mutated child, then the unmutated children
        batch = np.concatenate([particles.reshape(-1, G), children[rest]])
        fit = score(batch)
        vals = fit.values[: len(idx) * K].reshape(len(idx), K)
        pick = np.arange(n)  # row of each child's chosen genome in ``batch``
        pick[rest] = len(idx) * K + np.arange(len(rest))
        pick[idx] = np.arange(len(idx)) * K + resample(vals, self.tau, rng, self.floor)
        return batch[pick], take(fit, pick), len(batch)


@dataclass(frozen=True)
class Loop:
    """The generation loop's settings."""

    population: int
    generations: int
    elitism: int = 1
    q: int = 2  # tournament size
    crossover: str = "uniform"  # uniform, one_point, two_point
    p_crossover: float = 1.0
    unit: int = 1  # one_point / two_point cut at multiples of this many genes (a path: 2)
    max_evaluations: int | None = None  # stop once this many genomes were scored
    anneal: float = 0.0


def initial(size: int, bounds: Array, spread_: float, rng: np.random.Generator) -> Array:
    """Genome 0 is all zeros (the problem's own starting point: raw odometry, a predicted
    pose); the rest uniform in ±spread × bound."""
    genes = rng.uniform(-1.0, 1.0, (size, len(bounds))) * (spread_ * bounds)
    genes[0] = 0.0
    return genes


def ranks(values: Array) -> Array:
    """Rank in [0, 1] of each individual, 1 = best (ties broken by position)."""
    order = np.argsort(values, kind="stable")
    r = np.empty(len(values))
    r[order] = np.arange(len(values)) / max(len(values) - 1, 1)
    return r


def take(fit: FitnessResult, idx: NDArray[np.intp]) -> FitnessResult:
    return FitnessResult(fit.values[idx], {k: v[idx] for k, v in fit.terms.items()})


def join(a: FitnessResult, b: FitnessResult) -> FitnessResult:
    return FitnessResult(
        np.concatenate([a.values, b.values]),
        {k: np.concatenate([a.terms[k], b.terms[k]]) for k in a.terms},
    )


def _scale(anneal: float, step: int, steps: int) -> float:
    """The spread's share at ``step`` (1-based) of ``steps``."""
    return 1.0 - anneal * (step - 1) / max(steps - 1, 1) if anneal else 1.0


@dataclass
class Evolved:
    """The last generation (genes (P, G), their fitness) and the genomes scored in all."""

    genes: Array
    fit: FitnessResult
    evaluations: int

    @property
    def best(self) -> int:
        return int(np.argmax(self.fit.values))


def evolve(
    genes: Array,
    score: Score,
    loop: Loop,
    mutation: Mutation,
    rng: np.random.Generator,
    on_generation: OnGeneration | None = None,
) -> Evolved:
    """The GA from the initial ``genes`` (P, G): each generation keeps the ``elitism`` best,
    fills the rest by q-tournament selection, crossover (pairs give two children) and the
    ``mutation``, and scores only the new genomes; it stops after ``loop.generations`` or
    once ``loop.max_evaluations`` genomes were scored. ``on_generation(gen, evaluations,
    genes, fit)`` is called after scoring the initial genes (gen 0) and every generation."""
    P = loop.population
    assert len(genes) == P, "the initial genes are the population"
    fit = score(genes)
    evaluations = P
    if on_generation:
        on_generation(0, evaluations, genes, fit)
    n_child = P - loop.elitism
    n_pairs = (n_child + 1) // 2
    budget = loop.max_evaluations or float("inf")
    gen = 0
    while gen < loop.generations and evaluations < budget:
        gen += 1
        elite = np.argsort(-fit.values, kind="stable")[: loop.elitism]
        pa = tournament(fit.values, n_pairs, loop.q, rng)
        pb = tournament(fit.values, n_pairs, loop.q, rng)
        c1, c2 = crossover(genes[pa], genes[pb], loop.crossover, loop.p_crossover, rng, loop.unit)
        children = np.concatenate([c1, c2])[:n_child]
        rank = ranks(fit.values)
        parent_rank = np.concatenate([rank[pa], rank[pb]])[:n_child]
        children, child_fit, used = mutation(
            children, parent_rank, score, rng, _scale(loop.anneal, gen, loop.generations)
        )
        if child_fit is None:
            child_fit = score(children)
            used += len(children)
        evaluations += used
        genes = np.concatenate([genes[elite], children])
        fit = join(take(fit, elite), child_fit)
        if on_generation:
            on_generation(gen, evaluations, genes, fit)
    return Evolved(genes, fit, evaluations)


def hill_climb(
    current: Array,
    fit: FitnessResult,
    score: Score,
    bounds: Array,
    *,
    budget: int,
    batch: int,
    sigma: float,
    p_gene: float,
    rng: np.random.Generator,
    evaluations: int = 1,
    anneal: float = 0.0,
    on_step: OnGeneration | None = None,
) -> tuple[Array, FitnessResult, int]:
    """Random-mutation hill climbing from ``current`` (1, G) of fitness ``fit``: ``batch``
    mutants at a time (each gene with probability ``p_gene``, at least one, moves by
    N(0, (sigma · bound)²)), the best replacing the current genome when at least as fit,
    until ``budget`` genomes (``evaluations`` so far) were scored. Returns the genome, its
    fitness and the evaluations."""
    G = len(bounds)
    steps = -(-(budget - evaluations) // batch)
    it = 0
    while evaluations < budget:
        it += 1
        n = min(batch, budget - evaluations)
        mask = rng.random((n, G)) < p_gene
        mask[np.arange(n), rng.integers(0, G, n)] = True
        step = sigma * _scale(anneal, it, steps) * bounds
        cand = np.clip(current + mask * rng.normal(size=mask.shape) * step, -bounds, bounds)
        got = score(cand)
        evaluations += n
        b = int(np.argmax(got.values))
        if got.values[b] >= fit.values[0]:
            current, fit = cand[b : b + 1], take(got, np.array([b]))
        if on_step:
            on_step(it, evaluations, current, fit)
    return current, fit, evaluations
