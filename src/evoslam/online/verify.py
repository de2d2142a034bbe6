"""Loop closures verified against the graph and against each other before they enter it.

A closure the matcher accepted (score and free-space tests, :mod:`evoslam.online.loops`)
can still be wrong: two similar places. Two tests keep such closures out:

1. **Against the graph** — the squared Mahalanobis distance between the closure and the
   graph's estimate of the same relative pose, under both covariances (the graph's from
   iSAM2's marginals). The graph's covariances come from the matches' and can be off by a
   factor on a log nobody tuned them on; gating on them as they are would either let
   wrong closures through or keep right ones out. So the distance is divided by the
   factor by which the median over the recent closures (once there are ten) exceeds χ²'s
   median (3 dof: 2.37), never below 1, before it meets the gate (χ² 0.999: 16.27). A
   minority of wrong closures moves that median little.
2. **Against each other** — after a long excursion, the first right closures disagree
   with the graph (the drift it is about to correct), so a closure the gate holds back is
   kept for a while; when ``group`` held-back closures agree with each other (each
   predicts the others' relative poses through the graph's short chains between their
   ends: pairwise consistency, as in PCM), they enter together. A wrong closure, made by
   one pair of similar places, finds no such group.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from evoslam import geometry
from evoslam.online.graph import PoseGraph

Array = NDArray[np.float64]
CHI2_MEDIAN = 2.366  # of χ² with 3 degrees of freedom
MIN_SAMPLES = 10  # closures before the gate calibrates itself
CHAIN = np.diag([0.05, 0.05, 0.02]) ** 2  # the graph's short chains between two closures' ends


@dataclass(frozen=True)
class LoopEdge:
    """A closure: the pose of node k in node i's frame, its covariance in k's frame."""

    i: int
    k: int
    z: Array
    cov: Array


class Gate:
    """The two tests of the module docstring; :meth:`admit` applies them."""

    def __init__(self, gate: float, group: int = 3, window: int = 30,
                 recent: int = 50) -> None:
        self.gate, self.group, self.window, self.n_recent = gate, group, window, recent
        self.recent: list[float] = []
        self.held: list[LoopEdge] = []

    def scale(self) -> float:
        """How far the recent closures' distances exceed χ²'s (at least 1; 1 until there
        are ``MIN_SAMPLES``: the median of a few is the few themselves)."""
        if len(self.recent) < MIN_SAMPLES:
            return 1.0
        return max(1.0, float(np.median(self.recent)) / CHI2_MEDIAN)

    def admit(self, e: LoopEdge, graph: PoseGraph) -> list[LoopEdge]:
        """The closures that enter the graph now: ``e`` if the graph agrees, else ``e``
        with the held-back closures that agree with it once there are ``group`` of them."""
        d2 = graph.consistency(e.i, e.k, e.z, e.cov)
        scale = self.scale()
        self.recent = [*self.recent[-(self.n_recent - 1):], d2]
        if d2 <= self.gate * scale:
            return [e]
        self.held = [h for h in self.held if e.k - h.k <= self.window]
        agree = [h for h in self.held if self.pairwise(h, e, graph) <= self.gate * scale]
        if len(agree) + 1 >= self.group:
            self.held = [h for h in self.held if h not in agree]
            return [*agree, e]
        self.held.append(e)
        return []

    @staticmethod
    def pairwise(a: LoopEdge, b: LoopEdge, graph: PoseGraph) -> float:
        """Squared Mahalanobis distance between closure ``b`` and what closure ``a``
        predicts for it through the graph's chains a.i → b.i and a.k → b.k."""
        ii = geometry.relative(graph.pose(a.i), graph.pose(b.i))
        kk = geometry.relative(graph.pose(a.k), graph.pose(b.k))
        pred = geometry.compose(geometry.compose(geometry.inverse(ii), a.z), kk)
        r = geometry.relative(b.z, pred)
        r[2] = geometry.wrap(r[2])
        # a's covariance carried into b.k's frame, roughly: both closures' uncertainty
        c, s = np.cos(kk[2]), np.sin(kk[2])
        rot = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
        cov = rot @ a.cov @ rot.T + b.cov + CHAIN
        return float(r @ np.linalg.solve(cov, r))
