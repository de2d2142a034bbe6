"""How far a loop search must reach: the travel between two places along the map's links.

The front-end drifts with travel, so the graph's estimate of where an old submap lies
relative to the robot is uncertain in proportion to how far the robot went since it was
last tied to that submap — not since the start (a closure ties two places), and not by
the straight distance between them. :class:`Reach` keeps the submaps' links — each
submap to the next by the travel between their anchors, a closure by no travel — and
gives, for the current node, the least travel to every submap through those links
(Dijkstra over the submaps; no marginal of any node). The loop search turns that
travel into its candidates' radius and window (``loop.drift``): far along the links,
an old submap is searched for over a wide window, so that a region attached wrongly
early, or drifted on a long excursion, is found again and re-attached.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import dijkstra

Array = NDArray[np.float64]


class Reach:
    """The submaps' links and each node's travel (module docstring)."""

    def __init__(self) -> None:
        self.travel: list[float] = []  # per node: path length from the start [m]
        self.anchors: list[int] = []  # per submap: its anchor node
        self.links: dict[tuple[int, int], float] = {}  # (submap, submap) -> travel [m]
        self.tied: set[tuple[int, int]] = set()  # (lower, higher): linked by a closure
        self.graph: csr_matrix | None = None  # the links as a sparse matrix, while they hold
        self._from: tuple[int, Array] | None = None  # the last Dijkstra's source and result

    def add_node(self, step: Array) -> None:
        """The next node, a front-end step (previous node's frame) after the last."""
        last = self.travel[-1] if self.travel else 0.0
        self.travel.append(last + (math.hypot(step[0], step[1]) if self.travel else 0.0))

    def add_submap(self, anchor: int) -> None:
        """A submap starts at node ``anchor``: linked to the one before by their travel."""
        j = len(self.anchors)
        self.anchors.append(anchor)
        if j:
            self._link(j - 1, j, self.travel[anchor] - self.travel[self.anchors[j - 1]])

    def add_closure(self, anchor: int, k: int) -> None:
        """A closure between node ``anchor`` (a submap's, or one of its scans) and node
        ``k`` ties their submaps, the newest started at or before each (what lies between
        ``k`` and its submap's anchor is travel), and counts them in ``tied``."""
        i, j = self.submap_of(anchor), self.submap_of(k)
        if i != j:
            self._link(i, j, self.travel[k] - self.travel[self.anchors[j]])
            self.tied.add((min(i, j), max(i, j)))

    def submap_of(self, k: int) -> int:
        """The newest submap anchored at or before node ``k``."""
        return max(0, int(np.searchsorted(self.anchors, k, side="right")) - 1)

    def _link(self, i: int, j: int, d: float) -> None:
        key = (min(i, j), max(i, j))
        d = max(d, 0.0)
        if d < self.links.get(key, math.inf):  # most closures re-tie submaps already tied
            self.links[key] = d
            self.graph = self._from = None

    def distances(self, k: int) -> Array:
        """The least travel [m] from node ``k`` to every submap's anchor through the links."""
        n = len(self.anchors)
        c = self.submap_of(k)
        here = self.travel[k] - self.travel[self.anchors[c]]
        if n == 1:
            return np.array([here])
        if self.graph is None or self.graph.shape[0] != n:  # links changed since the last
            keys = np.array(list(self.links), dtype=np.intp).reshape(-1, 2)
            # a link of no travel still links (csgraph reads an explicit 0 as no edge)
            w = np.maximum(np.fromiter(self.links.values(), dtype=np.float64), 1e-9)
            self.graph = coo_matrix((w, (keys[:, 0], keys[:, 1])), shape=(n, n)).tocsr()
            self._from = None
        if self._from is None or self._from[0] != c:  # the searches of one submap share it
            self._from = (c, dijkstra(self.graph, directed=False, indices=c))
        d = self._from[1]
        return np.where(np.isfinite(d), d, self.travel[k]) + here
