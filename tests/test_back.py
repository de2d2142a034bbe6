"""The graph side's bookkeeping: which anchors a loop search brings up to date."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from evoslam.config import OnlineConfig
from evoslam.online.loops import SWEEP, candidates


@dataclass
class Light:
    anchor: int
    centre: np.ndarray
    finished: bool = True


class Estimates:
    """A graph's estimates as :func:`candidates` sees them: ``true`` (up to date) and
    ``known`` (what was last pulled); records which keys each call pulls."""

    def __init__(self, true: np.ndarray) -> None:
        self.true = true.copy()
        self.known = true.copy()
        self.pulled: list[set[int]] = []

    def __call__(self, keys: np.ndarray, pull: np.ndarray) -> np.ndarray:
        got = {int(k) for k in keys[pull]}
        self.pulled.append(got)
        self.known[list(got)] = self.true[list(got)]
        return self.known[keys]


def test_near_anchors_are_brought_up_to_date_and_far_ones_in_turn():
    oc = OnlineConfig()
    n = 3 * SWEEP + 5
    # anchors on a line 1 m apart, centres at the anchors
    poses = np.zeros((n, 3))
    poses[:, 0] = np.arange(n, dtype=float)
    subs = [Light(j, np.zeros(2)) for j in range(n)]
    est = Estimates(poses)
    # the far anchor 100 moved (a closure): it now lies where the robot is, at x = 0.5
    est.true[100] = [0.5, 0.0, 0.0]
    here = np.array([0.5, 0.0, 0.0])
    found_at = None
    cursor = 0
    for turn in range((n + SWEEP - 1) // SWEEP):
        ids, cursor = candidates(subs, est, here, n, oc, cursor)
        pulls = est.pulled[-1]
        # every anchor whose known estimate lies within twice the radius is pulled
        near = {j for j in range(n) if abs(est.known[j, 0] - 0.5) <= 2 * oc.loop.radius}
        assert near <= pulls | {100}
        assert len(pulls - near) <= SWEEP  # and at most SWEEP others
        if 100 in ids and found_at is None:
            found_at = turn
    # within one sweep over all anchors the moved one is found, nearest first
    assert found_at is not None
    assert candidates(subs, est, here, n, oc, cursor)[0][0] == 100


def test_every_anchor_is_brought_up_to_date_in_turn_while_the_map_grows():
    oc = OnlineConfig()
    far = np.array([1e4, 0.0, 0.0])  # the robot far from every anchor: only the sweep pulls
    n0, total = 300, 900
    poses = np.zeros((total, 3))
    poses[:, 0] = np.arange(total, dtype=float)
    est = Estimates(poses)
    subs = [Light(j, np.zeros(2)) for j in range(n0)]
    last = dict.fromkeys(range(n0), 0)  # the call that last pulled each anchor
    worst = 0
    cursor = 0
    for call in range(1, 1400):
        if call % 7 == 0 and len(subs) < total:  # a submap finished every few searches
            last[len(subs)] = call
            subs.append(Light(len(subs), np.zeros(2)))
        _, cursor = candidates(subs, est, far, len(subs), oc, cursor)
        for j in est.pulled[-1]:
            worst = max(worst, call - last[j])
            last[j] = call
    n = len(subs)
    assert worst <= -(-n // SWEEP) + 1  # at most ⌈n / SWEEP⌉ searches between two pulls
    assert max(1399 - c for c in last.values()) <= -(-n // SWEEP) + 1


def test_unfinished_and_recent_submaps_are_no_candidates():
    oc = OnlineConfig()
    subs = [
        Light(0, np.zeros(2)),
        None,
        Light(2, np.zeros(2), finished=False),
        Light(3, np.zeros(2)),
    ]
    est = Estimates(np.zeros((4, 3)))
    assert candidates(subs, est, np.zeros(3), 4, oc, 0)[0] == [0, 3]
    assert candidates(subs, est, np.zeros(3), 3, oc, 0)[0] == [0]  # 3 is too recent
