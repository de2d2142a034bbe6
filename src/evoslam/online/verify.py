"""Loop closures verified against the graph and against each other before they enter it.

A closure the matcher accepted (score and free-space tests, :mod:`evoslam.online.loops`)
can still be wrong: two similar places. Two tests keep such closures out:

1. **Against the graph** — the squared Mahalanobis distance between the closure and the
   graph's estimate of the same relative pose, under both covariances (the graph's from
   iSAM2's marginals). The graph's covariances come from the matches' and can be off by a
   factor on a log nobody tuned them on; gating on them as they are would either let
   wrong closures through or keep right ones out. So the distance is divided by the
   factor by which the median over the recent closures (once there are ten) exceeds χ²'s
   median (3 dof: 2.37), between 1 and 4, before it meets the gate (χ² 0.999: 16.27). A
   minority of wrong closures moves that median little; the cap keeps a majority from
   opening the gate for themselves.
2. **Against each other** — after a long excursion, the first right closures disagree
   with the graph (the drift it is about to correct), so a closure the gate holds back is
   kept for a while (``window`` nodes); when ``group`` held-back closures agree with each
   other — every pair: each predicts the other's relative pose through the graph's short
   chains between their ends, PCM's pairwise test, and the group is grown greedily from
   the newest — they enter together. A wrong closure, made by
   one pair of similar places, finds no such group. Nor is a closure held back when the
   same scan, matched in the same search against a submap that shares scans with its own,
   lies where the graph agrees and not where it says: one map cannot hold the scan in two
   places, and successive scans repeat one alias (a corridor's doors one period on) so
   that they would agree with each other.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gtsam
import numpy as np
from numpy.typing import NDArray

from evoslam import geometry
from evoslam.online.graph import PoseGraph

Array = NDArray[np.float64]
CHI2_MEDIAN = 2.366  # of χ² with 3 degrees of freedom
MIN_SAMPLES = 10  # closures before the gate calibrates itself
MAX_SCALE = 4.0  # the most the calibration may widen the gate
CHAIN = np.diag([0.05, 0.05, 0.02]) ** 2  # the graph's short chains between two closures' ends


@dataclass(frozen=True, eq=False)  # identity: two closures may share (i, k)
class LoopEdge:
    """A closure: the pose of node k in node i's frame, its covariance in k's frame;
    ``by``: the source that made it when not the loop search (a fault injecting closures,
    :class:`~evoslam.online.back.ClosureSource`: verified the same, told what enters)."""

    i: int
    k: int
    z: Array
    cov: Array
    by: Any = None


class Gate:
    """The two tests of the module docstring; :meth:`admit` applies them."""

    def __init__(self, gate: float, group: int = 3, window: int = 30, recent: int = 50) -> None:
        self.gate, self.group, self.window, self.n_recent = gate, group, window, recent
        self.recent: list[float] = []
        self.held: list[LoopEdge] = []
        self.refused = False  # the last closure admit saw was an alias, kept from groups

    def scale(self) -> float:
        """How far the recent closures' distances exceed χ²'s: at least 1, at most
        ``MAX_SCALE`` (wrong closures in the window must not open the gate for more of
        them), 1 until there are ``MIN_SAMPLES`` (the median of a few is the few)."""
        if len(self.recent) < MIN_SAMPLES:
            return 1.0
        return min(MAX_SCALE, max(1.0, float(np.median(self.recent)) / CHI2_MEDIAN))

    def limit(self) -> float:
        """The gate as it stands: χ² 0.999 times the calibration (:meth:`scale`)."""
        return self.gate * self.scale()

    def admit(
        self, e: LoopEdge, graph: PoseGraph, contradicted: Callable[[float], bool] | None = None
    ) -> list[LoopEdge]:
        """The closures that enter the graph now: ``e`` if the graph agrees, else ``e``
        with the held-back closures that agree with it once there are ``group`` of them.
        A closure the graph disagrees with and that ``contradicted(limit)`` (asked only
        then, with the gate ``e`` met) says is an alias — the same scan placed elsewhere in
        the same map, where the graph agrees — is not held back for a group (``refused``)."""
        self.refused = False
        d2 = graph.consistency(e.i, e.k, e.z, e.cov)
        limit = self.limit()
        self.recent = [*self.recent[-(self.n_recent - 1) :], d2]
        if d2 <= limit:
            return [e]
        if contradicted is not None and contradicted(limit):
            self.refused = True
            return []
        self.held = [h for h in self.held if e.k - h.k <= self.window]
        group = [e]  # grown greedily: each member agrees with every one before it
        for h in reversed(self.held):
            if all(self.pairwise(h, g, graph) <= limit for g in group):
                group.append(h)
        if len(group) >= self.group:
            self.held = [h for h in self.held if not any(h is g for g in group)]
            return group[::-1]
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
        # a's covariance carried from a.k's frame into b.k's (with its lever arm), b's own,
        # and the short chains between the ends
        ad = gtsam.Pose2(*map(float, kk)).inverse().AdjointMap()
        cov = ad @ a.cov @ ad.T + b.cov + CHAIN
        return float(r @ np.linalg.solve(cov, r))
