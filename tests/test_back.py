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
    for turn in range((n + SWEEP - 1) // SWEEP):
        ids = candidates(subs, est, here, n, oc, turn)
        pulls = est.pulled[-1]
        # every anchor whose known estimate lies within twice the radius is pulled
        near = {j for j in range(n) if abs(est.known[j, 0] - 0.5) <= 2 * oc.loop_radius}
        assert near <= pulls | {100}
        assert len(pulls - near) <= SWEEP  # and at most SWEEP others
        if 100 in ids and found_at is None:
            found_at = turn
    # within one sweep over all anchors the moved one is found, nearest first
    assert found_at is not None
    assert candidates(subs, est, here, n, oc, 99)[0] == 100


def test_unfinished_and_recent_submaps_are_no_candidates():
    oc = OnlineConfig()
    subs = [Light(0, np.zeros(2)), None, Light(2, np.zeros(2), finished=False),
            Light(3, np.zeros(2))]
    est = Estimates(np.zeros((4, 3)))
    assert candidates(subs, est, np.zeros(3), 4, oc, 0) == [0, 3]
    assert candidates(subs, est, np.zeros(3), 3, oc, 0) == [0]  # 3 is too recent
