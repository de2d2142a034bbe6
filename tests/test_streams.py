"""A run's random streams: named, each made from the one seed, apart from each other."""

from __future__ import annotations

import numpy as np
import pytest


def test_a_runs_streams_are_the_seeds_children_by_their_numbers_and_distinct():
    from evoslam.streams import CHILDREN, Streams

    s = Streams(7)
    np.testing.assert_array_equal(s.main().random(4), np.random.default_rng(7).random(4))
    firsts = {}
    for name, k in CHILDREN.items():
        # child k as SeedSequence(seed).spawn numbers it (how stored runs made them)
        old = np.random.default_rng(np.random.SeedSequence(7).spawn(len(CHILDREN))[k])
        np.testing.assert_array_equal(s.rng(name).random(4), old.random(4))
        firsts[name] = s.rng(name).random()
    assert len(set(firsts.values())) == len(CHILDREN)  # no two streams alike
    # the forms the faults and the loop searches made them in before they had names
    faults = zip(("dropout", "slip", "false"), np.random.default_rng(7).spawn(3), strict=True)
    for name, old in faults:
        np.testing.assert_array_equal(s.rng(name).random(4), old.random(4))
    loops, before = s.seeds("loops"), np.random.SeedSequence(7).spawn(4)[3]
    for _ in range(3):  # each search its own generator, in turn
        a, b = (np.random.default_rng(q.spawn(1)[0]).random(4) for q in (loops, before))
        np.testing.assert_array_equal(a, b)
    with pytest.raises(KeyError):
        s.rng("front")  # only the named ones
