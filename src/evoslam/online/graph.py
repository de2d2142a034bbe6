"""The back-end: a GTSAM pose graph over the processed scans, optimised incrementally (iSAM2).

Front-end edges are Gaussian; loop edges carry a robust noise model (Cauchy or
Huber) so that a wrong closure that slipped past verification is
down-weighted instead of bending the map. A final batch Levenberg–Marquardt
pass polishes the incremental solution.
"""

from __future__ import annotations

import gtsam
import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


def _pose(p: Array) -> gtsam.Pose2:
    return gtsam.Pose2(float(p[0]), float(p[1]), float(p[2]))


def gaussian(cov: Array) -> gtsam.noiseModel.Base:
    """A Gaussian noise model of a full covariance (3, 3) of a between-factor's error."""
    return gtsam.noiseModel.Gaussian.Covariance(np.asarray(cov, dtype=np.float64))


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
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(0.01)
        params.relinearizeSkip = 10  # GTSAM's default: checking every update grew with the log
        self.isam = gtsam.ISAM2(params)
        self.graph = gtsam.NonlinearFactorGraph()  # everything, for the final batch pass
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
        self._add(prior)
        self._values.insert(0, _pose(first))
        self._estimate = np.zeros((256, 3))  # rows 0..n-1: the current estimate (grows)
        self._estimate[0] = first
        self._fresh = np.ones(256, dtype=bool)  # rows not yet pulled since refresh(): False
        self._marginals: dict[int, Array] = {}  # iSAM2's, since the last update
        self._edges: list[tuple[Array, Array]] = [(np.zeros(3), np.zeros((3, 3)))]
        self.n = 1
        self.solved = 0  # nodes iSAM2 holds
        self.update()

    def _add(self, factor: gtsam.NonlinearFactor) -> None:
        self._pending.add(factor)
        self.graph.add(factor)

    def add_node(self, relative: Array, guess: Array, cov: Array | None = None) -> int:
        """Node n with a front-end edge from node n−1 (``cov``: its covariance in node n's
        frame, else the constant odometry noise); returns its key."""
        k = self.n
        noise = self.odom_noise if cov is None else gaussian(cov)
        self._add(gtsam.BetweenFactorPose2(k - 1, k, _pose(relative), noise))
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

    def add_loop(self, i: int, j: int, relative: Array, cov: Array | None = None) -> None:
        """A loop edge: pose of node j in the frame of node i (``cov``: its covariance in
        node j's frame, else the constant loop noise), with the robust kernel."""
        noise = (
            self.loop_noise
            if cov is None
            else robust_noise(np.zeros(3), self.robust, self.robust_k, cov)
        )
        self._add(gtsam.BetweenFactorPose2(i, j, _pose(relative), noise))
        self.loops += 1

    def consistency(self, i: int, j: int, relative: Array, cov: Array) -> float:
        """Squared Mahalanobis distance of a loop measurement (pose of node j in node i's
        frame, covariance ``cov`` in node j's frame) from the graph's current estimate of
        it, under both uncertainties: the estimate's from iSAM2's marginals of the two nodes
        (their correlation left out, which errs towards accepting; a node iSAM2 does not hold
        yet gets the last one's carried along the front-end edges since), the
        measurement's own."""
        si = self.marginal(i)
        sj = self.marginal(j)
        est = _pose(self.pose(i)).between(_pose(self.pose(j)))
        h = -est.inverse().AdjointMap()  # d between / d pose i (pose j's Jacobian is I)
        s_est = h @ si @ h.T + sj
        r = _pose(relative).localCoordinates(est)
        return float(r @ np.linalg.solve(s_est + np.asarray(cov, dtype=np.float64), r))

    def marginal(self, k: int) -> Array:
        """Node k's marginal covariance (in its own frame)."""
        last = min(k, self.solved - 1)
        if last not in self._marginals:
            self._marginals[last] = np.asarray(self.isam.marginalCovariance(last), dtype=np.float64)
        cov = self._marginals[last]
        for j in range(last + 1, k + 1):  # x_j = x_j-1 ∘ rel: δ_j = Ad(rel⁻¹) δ_j-1 + δ_rel
            rel, edge = self._edges[j]
            ad = _pose(rel).inverse().AdjointMap()
            cov = ad @ cov @ ad.T + edge
        return cov

    def update(self, extra: int = 0) -> None:
        """Feed pending factors to iSAM2 (plus ``extra`` relinearisation steps)."""
        self.isam.update(self._pending, self._values)
        self.solved = self.n
        for _ in range(extra):
            self.isam.update()
        self._pending = gtsam.NonlinearFactorGraph()
        self._values = gtsam.Values()
        self._marginals.clear()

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
        res = gtsam.LevenbergMarquardtOptimizer(self.graph, init, params).optimize()
        self._estimate[: self.n] = _poses(res, self.n)
        self._fresh[: self.n] = True
        return self.poses()


def _poses(values: gtsam.Values, n: int) -> Array:
    """Nodes 0..n−1 (the only values, keys in order) as an (n, 3) array, in one call."""
    out = np.asarray(gtsam.utilities.extractPose2(values), dtype=np.float64)
    assert out.shape == (n, 3)
    return out
