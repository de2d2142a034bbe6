"""The back-end: a GTSAM pose graph over the processed scans, optimised incrementally (iSAM2).

Front-end edges are Gaussian; loop edges carry a robust noise model (Cauchy or
Huber) so that a wrong closure that slipped past verification is
down-weighted instead of bending the map. A final batch Levenberg–Marquardt
pass polishes the incremental solution.

**It never fails a run.** Every measurement and covariance is checked as it enters
(finite; a covariance symmetric with its variances clamped to what a float can hold
against the others: a near-singular one makes GTSAM's elimination fail), and when
GTSAM still finds the system indeterminate (``RuntimeError`` out of iSAM2 or the
batch optimiser) the graph recovers in steps, each a fresh iSAM2 over the whole
graph: without the loop closures that came with the failing update; then with
every front-end edge at the constant odometry noise; last, the front-end's chain
alone. The batch optimiser's failure keeps iSAM2's estimate. Each recovery is
recorded (:attr:`PoseGraph.recoveries`; ``backend_recoveries`` in metrics.json).
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
MIN_VAR = 1e-8  # the smallest variance an edge may claim (σ 0.1 mm, 0.1 mrad) ...
MAX_VAR = 1e8  # ... and the largest (no information)
MAX_COORD = 1e7  # m: a relative motion beyond this is not a measurement
# the gate's marginals: iSAM2 is asked for one of every MARGINAL_STRIDE nodes, the others
# carried from it along their front-end edges, and each is asked once, when first needed
# (mostly while its node is the newest: 0.1 ms), then kept. Asked again later, an old
# node's costs a walk up a Bayes tree that grows with every lap's closures (16 ms late in
# a 15 000-scan log, against 0.2 ms early: what made time per scan grow along a long log);
# closures only shrink a marginal, so a kept one errs towards accepting, as leaving out
# the two nodes' correlation does
MARGINAL_STRIDE = 20
RELINEARIZE = 0.1  # iSAM2: a variable is relinearised when its update exceeds this ...
WILDFIRE = 0.01  # ... and back-substitution goes on only where a change exceeds this


def _pose(p: Array) -> gtsam.Pose2:
    return gtsam.Pose2(float(p[0]), float(p[1]), float(p[2]))


def checked_cov(cov: Array) -> Array | None:
    """``cov`` made safe for GTSAM's elimination: symmetric, its eigenvalues clamped to
    [MIN_VAR, MAX_VAR]; None when it is not a finite (3, 3) matrix."""
    c = np.asarray(cov, dtype=np.float64)
    if c.shape != (3, 3) or not np.all(np.isfinite(c)):
        return None
    vals, vecs = np.linalg.eigh(0.5 * (c + c.T))
    return (vecs * np.clip(vals, MIN_VAR, MAX_VAR)) @ vecs.T


def checked_motion(rel: Array) -> bool:
    """Whether a relative motion is a measurement at all (finite, within MAX_COORD)."""
    r = np.asarray(rel, dtype=np.float64)
    return bool(r.shape == (3,) and np.all(np.isfinite(r)) and np.all(np.abs(r[:2]) < MAX_COORD))


def gaussian(cov: Array) -> gtsam.noiseModel.Base:
    """A Gaussian noise model of a full covariance (3, 3) of a between-factor's error
    (checked: :func:`checked_cov`; an unusable one becomes "no information")."""
    c = checked_cov(cov)
    return gtsam.noiseModel.Gaussian.Covariance(np.eye(3) * MAX_VAR if c is None else c)


@dataclass
class _Factor:
    """One factor of the graph as entered, so that the graph can be rebuilt without it."""

    kind: str  # "prior", "edge" (front-end), "scan" (scan to scan) or "loop"
    factor: gtsam.NonlinearFactor
    i: int = 0
    j: int = 0
    relative: Array | None = None  # edges: the measurement, for the constant-noise rebuild


def robust_noise(
    sigmas: Array, kind: str, k: float, cov: Array | None = None
) -> gtsam.noiseModel.Base:
    base = (
        gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigmas, dtype=np.float64))
        if cov is None
        else gaussian(cov)
    )
    est = (
        gtsam.noiseModel.mEstimator.Cauchy.Create(k)
        if kind == "cauchy"
        else gtsam.noiseModel.mEstimator.Huber.Create(k)
    )
    return gtsam.noiseModel.Robust.Create(est, base)


class PoseGraph:
    """Nodes 0..n-1 (processed scans); ``add_node`` with its front-end edge, ``add_loop``."""

    def __init__(
        self,
        first: Array,
        odom_sigmas: Array,
        loop_sigmas: Array,
        robust: str = "huber",
        robust_k: float = 1.0,
    ):
        self.isam = _isam()
        self.graph = gtsam.NonlinearFactorGraph()  # everything, for the final batch pass
        self.factors: list[_Factor] = []  # the same, as entered (a rebuild starts from them)
        self.fresh_from = 0  # factors from here on have not been through iSAM2 yet
        self.recoveries: list[str] = []  # what the graph did to recover, in order
        self.odom_noise = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(odom_sigmas, float))
        self.loop_noise = robust_noise(loop_sigmas, robust, robust_k)
        self.robust, self.robust_k = robust, robust_k
        self.n = 0
        self.loops = 0
        self._pending = gtsam.NonlinearFactorGraph()
        self._values = gtsam.Values()
        prior = gtsam.PriorFactorPose2(
            0, _pose(first), gtsam.noiseModel.Diagonal.Sigmas(np.full(3, 1e-6))
        )
        self._add(_Factor("prior", prior))
        self._values.insert(0, _pose(first))
        self._estimate = np.zeros((256, 3))  # rows 0..n-1: the current estimate (grows)
        self._estimate[0] = first
        self._fresh = np.ones(256, dtype=bool)  # rows not yet pulled since refresh(): False
        self._marginals: dict[int, Array] = {}  # iSAM2's, as first asked (MARGINAL_STRIDE)
        self._edges: list[tuple[Array, Array]] = [(np.zeros(3), np.zeros((3, 3)))]
        self.n = 1
        self.solved = 0  # nodes iSAM2 holds
        self.update()

    def _add(self, f: _Factor) -> None:
        self.factors.append(f)
        self._pending.add(f.factor)
        self.graph.add(f.factor)

    def add_node(self, relative: Array, guess: Array, cov: Array | None = None) -> int:
        """Node n with a front-end edge from node n−1 (``cov``: its covariance in node n's
        frame, else the constant odometry noise); returns its key. A motion that is not
        a measurement (NaN, absurd) enters as no motion with no information, recorded."""
        k = self.n
        if not checked_motion(relative) or not checked_motion(guess):
            self.recoveries.append(f"node {k}: front-end edge not finite, entered as unknown")
            relative, cov = np.zeros(3), np.eye(3) * MAX_VAR
            guess = self._estimate[k - 1].copy()
        noise = self.odom_noise if cov is None else gaussian(cov)
        factor = gtsam.BetweenFactorPose2(k - 1, k, _pose(relative), noise)
        self._add(_Factor("edge", factor, k - 1, k, np.asarray(relative, dtype=np.float64)))
        self._edges.append(
            (
                np.asarray(relative, dtype=np.float64).copy(),
                np.asarray(noise.covariance(), dtype=np.float64),
            )
        )
        self._values.insert(k, _pose(guess))
        if k == len(self._estimate):
            self._estimate = np.concatenate([self._estimate, np.zeros_like(self._estimate)])
            self._fresh = np.concatenate([self._fresh, np.ones_like(self._fresh)])
        self._estimate[k] = guess
        self._fresh[k] = True
        self.n += 1
        return k

    def add_loop(self, i: int, j: int, relative: Array, cov: Array | None = None) -> bool:
        """A loop edge: pose of node j in the frame of node i (``cov``: its covariance in
        node j's frame, else the constant loop noise), with the robust kernel. Returns
        whether it went in: a loop that is not a measurement (a pose or covariance that is
        not finite, a node the graph does not have) is left out and recorded."""
        if not self._between("loop", i, j, relative, cov):
            return False
        self.loops += 1
        return True

    def add_scan(self, i: int, j: int, relative: Array, cov: Array) -> bool:
        """A scan-to-scan edge beside the front-end's (pose of node j in node i's frame,
        ``cov`` in node j's frame), with the robust kernel; not a loop closure, but left
        out with them when the graph falls back to the front-end's chain. Returns whether
        it went in (as :meth:`add_loop`)."""
        return self._between("scan", i, j, relative, cov)

    def _between(self, kind: str, i: int, j: int, relative: Array, cov: Array | None) -> bool:
        """A robust between-factor of ``kind`` ("loop" or "scan") from node i to node j, or,
        when it is not a measurement, a recorded refusal."""
        safe = None if cov is None else checked_cov(cov)
        ok = checked_motion(relative) and 0 <= i < self.n and 0 <= j < self.n and i != j
        if not ok or (cov is not None and safe is None):
            what = "loop" if kind == "loop" else "scan edge"
            self.recoveries.append(f"{what} {i}-{j}: not a measurement, left out")
            return False
        noise = (
            self.loop_noise
            if safe is None
            else robust_noise(np.zeros(3), self.robust, self.robust_k, safe)
        )
        self._add(_Factor(kind, gtsam.BetweenFactorPose2(i, j, _pose(relative), noise), i, j))
        return True

    def consistency(self, i: int, j: int, relative: Array, cov: Array) -> float:
        """Squared Mahalanobis distance of a loop measurement (pose of node j in node i's
        frame, covariance ``cov`` in node j's frame) from the graph's current estimate of
        it, under both uncertainties: the estimate's from the two nodes' marginals
        (:meth:`marginal`: iSAM2's of a node on a grid, as first asked, carried along the
        front-end edges; their correlation left out, which errs towards accepting), the
        measurement's own."""
        si = self.marginal(i)
        sj = self.marginal(j)
        est = _pose(self.pose(i)).between(_pose(self.pose(j)))
        h = -est.inverse().AdjointMap()  # d between / d pose i (pose j's Jacobian is I)
        s_est = h @ si @ h.T + sj
        r = _pose(relative).localCoordinates(est)
        return float(r @ np.linalg.solve(s_est + np.asarray(cov, dtype=np.float64), r))

    def marginal(self, k: int) -> Array:
        """Node k's marginal covariance (in its own frame): iSAM2's of the last node it
        holds up to k on the :data:`MARGINAL_STRIDE` grid, as it was when first asked,
        carried along the front-end edges since (which errs larger: what ties the nodes in
        between is left out)."""
        last = min(k, self.solved - 1)
        if last > 0:
            last -= last % MARGINAL_STRIDE  # one of every few nodes is asked; the rest carried
        cov = self._marginals.get(last)
        if cov is None:
            try:
                cov = self._marginals[last] = np.asarray(
                    self.isam.marginalCovariance(last), dtype=np.float64
                )
            except RuntimeError as exc:  # taken as certain: the gate errs towards keeping out
                self.recoveries.append(f"marginal of node {last}: {_first_line(exc)}")
                cov = np.zeros((3, 3))  # not kept: asked again next time
        for j in range(last + 1, k + 1):  # x_j = x_j-1 ∘ rel: δ_j = Ad(rel⁻¹) δ_j-1 + δ_rel
            rel, edge = self._edges[j]
            ad = _pose(rel).inverse().AdjointMap()
            cov = ad @ cov @ ad.T + edge
        return cov

    def update(self) -> None:
        """Feed pending factors to iSAM2; recover when it finds the system indeterminate."""
        try:
            self.isam.update(self._pending, self._values)
        except RuntimeError as exc:
            self._recover(_first_line(exc))
        self.solved = self.n
        self.fresh_from = len(self.factors)
        self._pending = gtsam.NonlinearFactorGraph()
        self._values = gtsam.Values()

    def _recover(self, why: str) -> None:
        """A fresh iSAM2 over the whole graph, in steps until one solves: without the new
        loop closures, then every front-end edge at the constant odometry noise, then the
        front-end's chain alone (always solvable: a prior and one edge per node)."""
        new_loops = [
            n for n, f in enumerate(self.factors) if n >= self.fresh_from and f.kind == "loop"
        ]
        steps = [
            (f"{len(new_loops)} new loop closures left out", set(new_loops), False),
            ("front-end edges at the odometry noise", set(new_loops), True),
            (
                "loop closures and scan edges left out, the front-end's chain alone",
                {n for n, f in enumerate(self.factors) if f.kind in ("loop", "scan")},
                True,
            ),
        ]
        for what, drop, constant in steps:
            if not drop and not constant:
                continue
            kept = [
                self._constant(f) if constant else f
                for n, f in enumerate(self.factors)
                if n not in drop
            ]
            graph = gtsam.NonlinearFactorGraph()
            for f in kept:
                graph.add(f.factor)
            values = gtsam.Values()
            for k in range(self.n):
                values.insert(k, _pose(self._estimate[k]))
            isam = _isam()
            try:
                isam.update(graph, values)
            except RuntimeError:
                continue
            self.recoveries.append(f"iSAM2 update at node {self.n - 1} failed ({why}): {what}")
            self.isam, self.graph, self.factors = isam, graph, kept
            self.loops = sum(f.kind == "loop" for f in kept)
            self._fresh[: self.n] = False
            self._marginals.clear()  # another graph: none of them holds
            return
        raise AssertionError("the front-end chain alone did not solve")  # a prior and edges

    def _constant(self, f: _Factor) -> _Factor:
        if f.kind != "edge":
            return f
        assert f.relative is not None
        rel = _pose(f.relative)
        return _Factor(
            "edge", gtsam.BetweenFactorPose2(f.i, f.j, rel, self.odom_noise), f.i, f.j, f.relative
        )

    def refresh(self) -> None:
        """From now on, a node's estimate is iSAM2's current one, pulled when it is asked for
        (pulling every node after every closure made time per scan grow with the log): so a
        node asked for after a later update gets that update's estimate, while nodes added
        since keep their guesses chained from the front-end (deterministic either way)."""
        self._fresh[: self.solved] = False

    def _pull(self, keys: NDArray[np.intp]) -> None:
        for k in keys[~self._fresh[keys]]:
            p = self.isam.calculateEstimatePose2(int(k))
            self._estimate[k] = (p.x(), p.y(), p.theta())
            self._fresh[k] = True

    def pose(self, k: int) -> Array:
        if not self._fresh[k]:
            self._pull(np.array([k]))
        return self._estimate[k].copy()

    def poses(self) -> Array:
        self._pull(np.arange(self.n))
        return self._estimate[: self.n].copy()

    def poses_of(self, keys: NDArray[np.intp], pull: NDArray[np.bool_] | None = None) -> Array:
        """The current estimate of nodes ``keys`` (K, 3); with ``pull``, only those keys are
        brought up to date, the others keep the estimate they had when last asked for."""
        self._pull(keys if pull is None else keys[pull])
        return self._estimate[keys]

    def optimise_batch(self) -> Array:
        """Levenberg–Marquardt over the whole graph from the incremental solution."""
        if self._pending.size():
            self.update()
        init = self.isam.calculateEstimate()
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(50)
        try:
            res = gtsam.LevenbergMarquardtOptimizer(self.graph, init, params).optimize()
            out = _poses(res, self.n)
            if not np.all(np.isfinite(out)):
                raise RuntimeError("the batch solution is not finite")
        except RuntimeError as exc:
            self.recoveries.append(
                f"batch optimisation failed, iSAM2's estimate kept: {_first_line(exc)}"
            )
            out = _poses(init, self.n)
        self._estimate[: self.n] = out
        self._fresh[: self.n] = True
        return self.poses()


def _isam() -> gtsam.ISAM2:
    # GTSAM's relinearisation (a pose whose update exceeds 0.1, checked every 10th
    # update); back-substitution stops where a change falls below 1 cm / 0.01 rad (the
    # wildfire threshold; GTSAM's is 0.001). At 0.01 and 0.001 every lap's closures were
    # relinearised and back-substituted through the whole graph, and the graph side's time
    # per scan grew with it (docs/decisions.md, "Scale").
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(RELINEARIZE)
    params.relinearizeSkip = 10
    gn = gtsam.ISAM2GaussNewtonParams()
    gn.setWildfireThreshold(WILDFIRE)
    params.setOptimizationParams(gn)
    return gtsam.ISAM2(params)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _poses(values: gtsam.Values, n: int) -> Array:
    """Nodes 0..n−1 (the only values, keys in order) as an (n, 3) array, in one call."""
    out = np.asarray(gtsam.utilities.extractPose2(values), dtype=np.float64)
    assert out.shape == (n, 3)
    return out
