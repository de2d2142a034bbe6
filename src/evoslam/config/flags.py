"""The settings ``evoslam run`` takes as flags, declared once.

Each entry names the setting a flag sets, its type and its help. ``evoslam run``'s options
are made from this table (``cli/run.py``), and so are the overrides the flags make
(:func:`overrides`) and the check that the run reads each flag it was given
(:func:`unread`, refused with the config file's settings by :func:`evoslam.api.settings`).
A flag for another setting is one entry here.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from evoslam.config.methods import reads
from evoslam.config.run import RunConfig
from evoslam.errors import ConfigError


@dataclass(frozen=True)
class Flag:
    """One setting as a flag: ``key`` is ``section.name`` (or a top-level name)."""

    key: str
    type: type
    help: str
    names: tuple[str, ...] = ()  # its option's names when not --the-name
    option: dict[str, Any] = field(default_factory=dict)  # typer.Option's others (min, ...)

    def flag(self, name: str) -> str:
        """How the command line spells it."""
        return self.names[0] if self.names else "--" + name.replace("_", "-")


RUN_FLAGS: dict[str, Flag] = {
    "method": Flag(
        "method",
        str,
        "Optimiser: hom (online default), ga, lbgaom, rmhc, odometry (path default); "
        "pf, de, es on the path pipeline",
    ),
    "pipeline": Flag(
        "pipeline",
        str,
        "online (default: scan matching, submaps, loop closure, pose graph) or path "
        "(the thesis' whole-path optimisation)",
    ),
    "seed": Flag("seed", int, "Random seed", option={"min": 0}),
    "threads": Flag(
        "threads",
        int,
        "Cores to use [default: 0, all (NUMBA_NUM_THREADS); worker processes from 2 cores up]",
    ),
    "resolution": Flag("grid.resolution", float, "Map resolution [m]"),
    "layer": Flag("fitness.layer", int, "Map fitness: Layer 1 or 2"),
    "generations": Flag("ga.generations", int, "GA generations"),
    "population": Flag("ga.population", int, "GA population size"),
    "p_crossover": Flag("ga.p_crossover", float, "Crossover probability"),
    "p_mutation": Flag("ga.p_mutation", float, "Mutation probability per gene"),
    "q": Flag("ga.q", int, "Tournament size", names=("--q",)),
    "crossover": Flag("ga.crossover", str, "uniform, one_point or two_point"),
    "segment_length": Flag("chromosome.segment_length", float, "Path segment length [m]"),
    "max_evaluations": Flag(
        "budget.max_evaluations",
        int,
        "Evaluation budget of the path optimiser (equal-budget comparisons)",
    ),
    "epsilon": Flag(
        "hom.epsilon", float, "HOM: spread of the worst-ranked individual [fraction of bound]"
    ),
    "n_mutation": Flag("hom.n_mutation", int, "HOM: particles per mutation"),
    "mutation": Flag("lbgaom.mutation", str, "LBGAOM mutation: gaussian or hom"),
}


def overrides(given: dict[str, Any]) -> dict[str, Any]:
    """The settings (RunConfig's sections) that the flags ``given`` (name: value, None:
    not given) set; a name not in :data:`RUN_FLAGS` is a ConfigError."""
    unknown = sorted(set(given) - set(RUN_FLAGS))
    if unknown:
        raise ConfigError(
            f"{', '.join(unknown)}: not a flag of evoslam run (they are: {', '.join(RUN_FLAGS)})"
        )
    out: dict[str, Any] = {}
    for name, value in given.items():
        if value is None:
            continue
        sec, _, key = RUN_FLAGS[name].key.rpartition(".")
        (out.setdefault(sec, {}) if sec else out)[key] = value
    return out


def unread(cfg: RunConfig, given: dict[str, Any]) -> list[str]:
    """The flags of ``given`` (spelt as on the command line) that the run ``cfg`` would
    ignore."""
    return [
        RUN_FLAGS[name].flag(name)
        for name, value in given.items()
        if value is not None and not reads(cfg, RUN_FLAGS[name].key)
    ]
