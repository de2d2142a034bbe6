"""The two global searches over (x, y, θ) of a saved map: HOM and AMCL's Monte Carlo
localisation, on the same field (:class:`~evoslam.localize.field.MapField`), the same
odometry noise model and the same unit of cost (an evaluation: one pose scored on the
scan's points).

- :class:`HOMSearch`, the thesis' hybrid (chapter 5): a population seeded over the free
  space; per scan every individual moves by the odometry step, is re-scored, the worst few
  are replaced by fresh samples, and a few generations of 2-tournaments, uniform crossover
  and HOM's particle-filter mutation (each child's particles spread by its parent's rank,
  one kept by weight; :func:`evoslam.evolve.core.resample`) run. It has converged when the
  best individual has been one hypothesis, clearly ahead of any other, for a few scans.
- :class:`MCL`, the baseline as ROS amcl runs it: the odometry motion model, the
  likelihood-field weight 1 + Σ p³, KLD-adaptive resampling every scan and random
  injection when the short-term average likelihood falls below the long-term one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba
import numpy as np
from numpy.typing import NDArray
from scipy.stats import norm

from evoslam import geometry
from evoslam.config.localize import GlobalConfig, MCLConfig
from evoslam.evolve.core import ranks, resample, spread
from evoslam.evolve.operators import crossover, tournament
from evoslam.localize.field import MapField, heading_candidates, scan_directions

Array = NDArray[np.float64]
TEMPERATURE_FLOOR = 1e-12  # as the online pose search's: equal particles draw uniformly


def sample_motion(poses: Array, step: Array, alpha: tuple[float, ...], rng) -> Array:
    """``poses`` (N, 3) each moved by the odometry ``step`` (its motion in the frame of the
    last pose) with noise: the odometry model of *Probabilistic Robotics* (table 5.6) as ROS
    amcl draws it (a step backwards turns by the smaller angle; σ, not σ², from the α's)."""
    a1, a2, a3, a4 = alpha
    trans = math.hypot(step[0], step[1])
    rot1 = math.atan2(step[1], step[0]) if trans >= 0.01 else 0.0
    rot2 = float(geometry.wrap(step[2] - rot1))

    def small(a: float) -> float:  # a turn's size, forwards or backwards
        return min(abs(float(geometry.wrap(a))), abs(float(geometry.wrap(a - math.pi))))

    r1, r2 = small(rot1), small(rot2)
    n = len(poses)
    rot1_hat = rot1 - rng.normal(0.0, math.sqrt(a1 * r1 * r1 + a2 * trans * trans), n)
    trans_hat = trans - rng.normal(0.0, math.sqrt(a3 * trans * trans + a4 * (r1 * r1 + r2 * r2)), n)
    rot2_hat = rot2 - rng.normal(0.0, math.sqrt(a1 * r2 * r2 + a2 * trans * trans), n)
    heading = poses[:, 2] + rot1_hat
    return np.column_stack(
        [
            poses[:, 0] + trans_hat * np.cos(heading),
            poses[:, 1] + trans_hat * np.sin(heading),
            geometry.wrap(heading + rot2_hat),
        ]
    )


def one_hypothesis(a: Array, b: Array, apart: float) -> bool:
    """Are poses ``a`` and ``b`` one hypothesis seen twice: within ``apart``/2 m and 0.3
    rad (a convergence's best climber, scan after scan; a tracked pose's challenger)?"""
    return bool(
        math.hypot(a[0] - b[0], a[1] - b[1]) < apart / 2
        and abs(float(geometry.wrap(a[2] - b[2]))) < 0.3
    )


@numba.njit(cache=True, nogil=True)
def cleared(genes: Array, fit: Array, apart: float, cap: int) -> tuple[Array, NDArray[np.int64]]:
    """Clearing (Pétrowski 1996): the fitness selection sees, with at most ``cap``
    individuals of each niche (within ``apart`` m and 0.5 rad of its best) keeping theirs
    and the rest 0 — so the population cannot collapse onto one hypothesis before the scans
    have ruled the others out. Also returns each niche's best, best first."""
    order = np.argsort(-fit)
    out = fit.copy()
    centres = np.empty(len(fit), dtype=np.int64)
    counts = np.zeros(len(fit), dtype=np.int64)
    n = 0
    a2 = apart * apart
    for i in order:
        home = -1
        for j in range(n):
            k = centres[j]
            dx = genes[i, 0] - genes[k, 0]
            dy = genes[i, 1] - genes[k, 1]
            dt = abs((genes[i, 2] - genes[k, 2] + math.pi) % (2 * math.pi) - math.pi)
            if dx * dx + dy * dy < a2 and dt < 0.5:
                home = j
                break
        if home < 0:
            centres[n] = i
            counts[n] = 1
            n += 1
        elif counts[home] < cap:
            counts[home] += 1
        else:
            out[i] = 0.0
    return out, centres[:n].copy()


@dataclass
class Update:
    """What one scan did to a search: its estimate, the estimate's score, the evaluations it
    took, and whether the search has converged."""

    pose: Array
    score: float
    evaluations: int
    converged: bool


@dataclass
class HOMSearch:
    """HOM over the whole map (see the module's docstring)."""

    cfg: GlobalConfig
    mf: MapField
    alpha: tuple[float, ...]
    rng: np.random.Generator
    genes: Array | None = field(init=False, default=None)
    keep: Array | None = field(init=False, default=None)
    best: Array | None = field(init=False, default=None)
    streak: int = field(init=False, default=0)
    leaders: Array = field(init=False, default_factory=lambda: np.zeros((0, 3)))
    sharp: Array = field(init=False, default_factory=lambda: np.zeros(0))  # their scores
    size: int = field(init=False, default=0)  # the population: by the free space's area
    top: NDArray[np.intp] = field(init=False, default_factory=lambda: np.zeros(0, np.intp))

    def __post_init__(self) -> None:
        c = self.cfg
        area = len(self.mf.free_xy) * self.mf.res**2
        self.size = max(c.population, min(c.max_population, round(c.density * area)))
        self.reset()

    def reset(self, keep: Array | None = None) -> None:
        """Start again: the next scan seeds a fresh population over the free space (``keep``:
        one individual there)."""
        self.genes, self.keep = None, None if keep is None else np.array(keep, dtype=float)
        self.best, self.streak = None, 0

    def seed(self, n: int, scan: Array) -> Array:
        """``n`` fresh individuals over the free space; a share ``informed`` of them with a
        heading that lays the scan's wall directions onto the map's
        (:func:`~evoslam.localize.field.heading_candidates`), the rest uniform."""
        m = round(self.cfg.informed * n)
        cand = None
        if m and self.mf.walls is not None and len(scan) > 2:
            cand = heading_candidates(self.mf.walls, scan_directions(scan), self.cfg.headings)
        if cand is None:
            return self.mf.uniform(n, self.rng)
        return np.concatenate(
            [self.mf.uniform(m, self.rng, cand), self.mf.uniform(n - m, self.rng)]
        )

    def shrink(self, n: int) -> None:
        """Keep ``n`` individuals: the leading niches' best and a random draw of the rest
        (while a pose is tracked the search only watches for a better one elsewhere, and
        its cost must not grow with the map)."""
        g = self.genes
        if g is None or len(g) <= n:
            return
        lead = self.top[:n]
        others = np.setdiff1d(np.arange(len(g)), lead)
        rest = np.sort(self.rng.choice(others, n - len(lead), replace=False))
        self.genes = np.concatenate([g[lead], g[rest]])
        self.top = np.arange(len(lead))

    def predict(self, step: Array) -> None:
        """Every individual moves by the odometry step as it is: the mutation is HOM's
        particle-filter step (noise here would scatter the best before they are scored)."""
        if self.genes is not None:
            self.genes = geometry.compose(self.genes, step)
        if self.keep is not None:
            self.keep = geometry.compose(self.keep, step)
        if self.best is not None:
            self.best = geometry.compose(self.best, step)

    def update(
        self,
        points: Array,
        scan: Array,
        generations: int | None = None,
        keep: Array | None = None,
        size: int | None = None,
    ) -> Update:
        """One scan: ``points`` the fitness' (the window's), ``scan`` this scan's own returns
        in their order (for the headings of fresh individuals); ``generations`` instead of
        the setting's, ``keep`` a pose to hold in the population (the tracked one), ``size``
        the population to run with instead of the map's (seeded, or cut by :meth:`shrink`)."""
        c, mf, rng = self.cfg, self.mf, self.rng
        K = c.n_mutation
        unit = np.array([c.spread[0], c.spread[0], c.spread[1]])
        if self.genes is None:
            self.genes = self.seed(size or self.size, scan)
            if self.keep is not None:
                self.genes[0] = self.keep
        elif size:
            self.shrink(size)
        genes = self.genes
        P = len(genes)
        fit = mf.mean_likelihood(genes, points)
        used = P
        if keep is not None:  # held at 0; the worst makes way (0 holds the best niche's best)
            w = int(np.argmin(fit))
            genes[w], fit[w] = genes[0], fit[0]
            genes[0] = keep
            fit[0] = mf.mean_likelihood(genes[:1], points)[0]
            used += 1
        n_new = round(c.immigrants * P)
        if n_new:  # the worst make way for fresh samples of the free space
            worst = np.argsort(fit, kind="stable")[:n_new]
            worst = worst[worst != 0] if keep is not None else worst
            genes[worst] = self.seed(len(worst), scan)
            fit[worst] = mf.mean_likelihood(genes[worst], points)
            used += len(worst)
        cap = max(1, round(c.niche * P))
        for _ in range(c.generations if generations is None else generations):
            sel, leaders = cleared(genes, fit, c.apart, cap)
            elite = leaders[: min(c.elites, P - 2)]  # the best of the best niches carry over
            n_child = P - len(elite)  # (fewer niches than elites: more children)
            n_pairs = (n_child + 1) // 2
            pa = tournament(sel, n_pairs, 2, rng)
            pb = tournament(sel, n_pairs, 2, rng)
            c1, c2 = crossover(genes[pa], genes[pb], "uniform", 1.0, rng, 1)
            children = np.concatenate([c1, c2])[:n_child]
            rank = ranks(sel)
            parent = np.concatenate([rank[pa], rank[pb]])[:n_child]
            sigma = spread(parent, unit, c.epsilon, c.sigma_min)
            batch = children[:, None, :] + rng.normal(size=(n_child, K, 3)) * sigma[:, None, :]
            batch[..., 2] = geometry.wrap(batch[..., 2])
            batch = batch.reshape(-1, 3)
            f = mf.mean_likelihood(batch, points)
            used += len(batch)
            pick = np.arange(n_child) * K + resample(
                f.reshape(n_child, K), c.tau, rng, TEMPERATURE_FLOOR
            )
            genes = np.concatenate([genes[elite], batch[pick]])
            fit = np.concatenate([fit[elite], f[pick]])
        # Lamarckian: the leading niches' best climb the sharp field (the tracker's σ) and
        # keep what they found; the verdict compares them there, where hypotheses separate
        _, leaders = cleared(genes, fit, c.apart, cap)
        top = leaders[: c.refine]
        sharp = np.empty(len(top))
        for j, i in enumerate(top):
            genes[i], sharp[j] = mf.climb(genes[i], points, c.iterations)
        fit[top] = mf.mean_likelihood(genes[top], points)
        used += len(top) * (c.iterations + 3)  # the climb's first cost, its steps, two scores
        self.genes = genes
        self.leaders, self.sharp, self.top = genes[top].copy(), sharp, top
        order = np.argsort(-sharp, kind="stable")
        b = int(top[order[0]])
        pose, score = genes[b].copy(), float(sharp[order[0]])
        far = np.hypot(*(genes[top, :2] - pose[:2]).T) > c.apart
        runner = float(sharp[far].max()) if far.any() else 0.0
        same = self.best is not None and one_hypothesis(pose, self.best, c.apart)
        clear = score >= c.accept and score - runner >= c.margin
        self.streak = self.streak + 1 if clear and (same or self.streak == 0) else int(clear)
        self.best = pose
        return Update(pose, score, used, self.streak >= c.confirm)


@dataclass
class MCL:
    """AMCL's Monte Carlo localisation (see the module's docstring)."""

    cfg: MCLConfig
    mf: MapField
    alpha: tuple[float, ...]
    rng: np.random.Generator
    reach: float = 30.0  # [m] the laser's range (AMCL's z_rand is 1 / range)
    particles: Array = field(init=False)
    weights: Array = field(init=False)
    w_slow: float = field(init=False, default=0.0)
    w_fast: float = field(init=False, default=0.0)

    def __post_init__(self) -> None:
        self.reset()

    def reset(self, keep: Array | None = None) -> None:
        """The global start: ``max_particles`` over the free space."""
        self.particles = self.mf.uniform(self.cfg.max_particles, self.rng)
        if keep is not None:
            self.particles[0] = keep
        self.weights = np.full(len(self.particles), 1.0 / len(self.particles))
        self.w_slow = self.w_fast = 0.0

    def predict(self, step: Array) -> None:
        self.particles = sample_motion(self.particles, step, self.alpha, self.rng)

    def update(self, points: Array, scan: Array | None = None) -> Update:
        c = self.cfg
        n = len(self.particles)
        p = self.mf.amcl_weight(self.particles, points, c.z_hit, c.z_rand, self.reach)
        w = self.weights * p
        total = float(w.sum())
        if total > 0:
            w_avg = total  # the weighted mean likelihood (weights sum to 1 before)
            self.weights = w / total
        else:  # no particle on free space: keep them, equally weighted
            w_avg = 0.0
            self.weights = np.full(n, 1.0 / n)
        for name, a in (("w_slow", c.alpha_slow), ("w_fast", c.alpha_fast)):
            old = getattr(self, name)
            setattr(self, name, w_avg if old == 0.0 else old + a * (w_avg - old))
        pose, share = self.estimate()
        self._resample()
        _, score = self.mf.climb(pose, points, 0)  # the tracker's measure, as HOM reports
        return Update(pose, score, n + 1, share >= 0.9)

    def _bins(self, poses: Array) -> NDArray[np.int64]:
        c = self.cfg
        ix = np.floor(poses[:, 0] / c.bin_xy).astype(np.int64)
        iy = np.floor(poses[:, 1] / c.bin_xy).astype(np.int64)
        it = np.floor((poses[:, 2] + math.pi) / c.bin_theta).astype(np.int64)
        return np.stack([ix, iy, it], axis=-1)

    def estimate(self) -> tuple[Array, float]:
        """The weighted mean of the heaviest bin and its neighbours (AMCL reports its
        heaviest cluster's mean), and the share of the weight there."""
        c, pts, w = self.cfg, self.particles, self.weights
        b = self._bins(pts)
        keys, inv = np.unique(b, axis=0, return_inverse=True)
        top = keys[int(np.argmax(np.bincount(inv.ravel(), weights=w)))]
        n_th = max(1, math.ceil(2 * math.pi / c.bin_theta))
        dth = np.abs(b[:, 2] - top[2]) % n_th
        near = (np.abs(b[:, :2] - top[:2]).max(axis=1) <= 1) & (np.minimum(dth, n_th - dth) <= 1)
        wn = w[near]
        s = float(wn.sum())
        if s <= 0:
            return pts[int(np.argmax(w))].copy(), 0.0
        xy = (pts[near, :2] * wn[:, None]).sum(axis=0) / s
        th = math.atan2(
            float((np.sin(pts[near, 2]) * wn).sum()), float((np.cos(pts[near, 2]) * wn).sum())
        )
        return np.array([xy[0], xy[1], th]), s

    def _kld_limit(self, k: NDArray[np.int64]) -> NDArray[np.float64]:
        """Fox's KLD bound on the particles for ``k`` occupied bins (Wilson–Hilferty)."""
        c = self.cfg
        z = float(norm.ppf(c.kld_z))
        km = np.maximum(k - 1, 1).astype(np.float64)
        b = 2.0 / (9.0 * km)
        n = np.ceil(km / (2 * c.kld_err) * (1 - b + np.sqrt(b) * z) ** 3)
        return np.where(k > 1, n, c.min_particles)

    def _resample(self) -> None:
        """Draw particles (a uniform one with probability 1 − w_fast/w_slow, else one by
        weight) until there are as many as the KLD bound asks for the bins they fill."""
        c, rng = self.cfg, self.rng
        M = c.max_particles
        inject = max(0.0, 1.0 - self.w_fast / self.w_slow) if self.w_slow > 0 else 0.0
        cdf = np.cumsum(self.weights)
        idx = np.minimum(np.searchsorted(cdf, rng.random(M) * cdf[-1], side="right"), len(cdf) - 1)
        new = self.particles[idx]
        fresh = rng.random(M) < inject
        if fresh.any():
            new[fresh] = self.mf.uniform(int(fresh.sum()), rng)
        if inject > 0:  # as amcl: the averages start again after an injection
            self.w_slow = self.w_fast = 0.0
        _, first = np.unique(self._bins(new), axis=0, return_index=True)
        k = np.zeros(M, dtype=np.int64)
        k[first] = 1
        k = np.cumsum(k)  # bins filled by the first n + 1 draws
        need = np.maximum(self._kld_limit(k), c.min_particles)
        n_ok = np.arange(1, M + 1) >= need
        n = int(np.argmax(n_ok)) + 1 if n_ok.any() else M
        self.particles = new[:n]
        self.weights = np.full(n, 1.0 / n)
