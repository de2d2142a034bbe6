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
    with pytest.raises(KeyError):
        s.rng("front")  # only the named ones
