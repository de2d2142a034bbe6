"""A run's random streams, named, each made from the run's one seed in one way.

The seed itself is the main stream (the online front-end's search, the path optimisers,
the simulator, the localiser). Every other stream is a child of the seed's
``numpy.random.SeedSequence``, by a fixed number, so that one stream's draws never move
another's: turning a fault on leaves the loop searches' draws as they were, and the health
check's searches draw the same whether or not loops were searched.

=============  =====  ============================================================
stream         child  drawn by
=============  =====  ============================================================
``dropout``    0      the dropout fault (which readings are lost)
``slip``       1      the wheel-slip fault (its bursts)
``false``      2      the false loop closures the faults inject into the graph
``loops``      3      the loop searches (each search spawns its own from it, in turn)
``health``     4      the health check's re-localising searches and the repair's
=============  =====  ============================================================

The children are numbered as ``SeedSequence(seed).spawn(n)`` numbers them, which is how
they were made before they had names (so stored runs re-run to the same bits).
"""

from __future__ import annotations

import numpy as np

CHILDREN = {"dropout": 0, "slip": 1, "false": 2, "loops": 3, "health": 4}


class Streams:
    """The random streams of a run seeded ``seed``."""

    def __init__(self, seed: int) -> None:
        self.seed = int(seed)

    def main(self) -> np.random.Generator:
        """The seed's own stream."""
        return np.random.default_rng(self.seed)

    def seeds(self, name: str) -> np.random.SeedSequence:
        """The stream ``name``'s seed sequence (for a part that spawns one generator per
        task from it, in turn)."""
        return np.random.SeedSequence(self.seed, spawn_key=(CHILDREN[name],))

    def rng(self, name: str) -> np.random.Generator:
        """The stream ``name``'s generator."""
        return np.random.default_rng(self.seeds(name))
