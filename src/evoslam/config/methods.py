"""The pipelines and methods ``evoslam run`` runs, each declared once.

An entry says which settings its run reads (whole sections, or single settings of a section
it shares), which checks run before any work (each with its own memory estimate), what it
scores, what it sets where the user set nothing, and what runs it. :class:`RunConfig`
takes its pipeline and method names, and their defaults, from :data:`PIPELINES`; the check
that a run reads every setting it is given (:func:`reads`, :func:`refuse_unused`), the
checks before any work (:func:`evoslam.run.steps.check_ready`, by the names of
:data:`evoslam.run.steps.CHECKS`) and the run itself (:func:`evoslam.run.steps.estimate`,
:func:`evoslam.evolve.pipeline.optimise`) look the entry up.

The settings sit below what runs them, so an entry names its runner (``module:function``)
rather than importing it; :func:`runner` finds it when the run starts. Adding a method is
one entry here and its module (with its settings' model, if it has settings).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

from pydantic import BaseModel

from evoslam.config.base import flatten, to_toml_dict
from evoslam.config.path import HOMConfig
from evoslam.config.schema import former_default, upgrade
from evoslam.errors import ConfigError

if TYPE_CHECKING:
    from evoslam.config.run import RunConfig

RUN_READS = frozenset({"log", "grid", "faults"})
"""The sections every run reads: the log, the map's grid and the faults."""

# the ``ga`` settings the budget's default is made of (RunConfig.evaluations): every path
# optimiser reads them
GA_BUDGET = ("ga.population", "ga.generations", "ga.elitism")
# the GA's own loop's settings, which HOM and LBGAOM run inside too (they bring their own
# mutation, so not ``ga.mutation_step``)
GA_LOOP = (
    *GA_BUDGET,
    "ga.p_crossover",
    "ga.p_mutation",
    "ga.q",
    "ga.crossover",
    "ga.init_spread",
    "ga.track_truth",
)
# HOM's settings its particle-filter mutation inside the GA reads, which HOM around a
# mean path (``hom.search = "mean"``) does not
HOM_IN_GA = ("n_mutation", "tau", "keep_parent", "p_individual", "p_window")
PATH_SEARCH = ("chromosome", "budget")  # every path optimiser's: the genes and the budget

LBGAOM_POPULATION = 80
LBGAOM_EVALUATIONS = 30_000


@dataclass(frozen=True)
class Method:
    """One method of one pipeline.

    ``reads``: the sections and single settings (``section.name``) its run reads beyond
    :data:`RUN_READS`, given the settings; ``checks``: the names of the checks run before
    any work (:data:`evoslam.run.steps.CHECKS`); ``optimise`` and ``fitness``: a path
    optimiser (``module:function``, called with the settings and an
    :class:`evoslam.evolve.pipeline.Search`) and what it scores (None: raw odometry);
    ``settle``: the method's own defaults, written into the settings where the user set
    none (so a saved config.toml reproduces the run)."""

    name: str
    reads: Callable[[RunConfig], frozenset[str]]
    checks: tuple[str, ...] = ()
    optimise: str | None = None
    fitness: Literal["grid", "lines"] | None = None
    settle: Callable[[dict[str, Any]], dict[str, Any]] | None = None


@dataclass(frozen=True)
class Pipeline:
    """A pipeline: its methods (the first is its default) and its runner
    (``module:function`` of ``(log, cfg, progress, truth)``), which returns the poses, what
    the run did and the search's history per generation."""

    name: str
    methods: dict[str, Method] = field(repr=False)
    run: str

    @property
    def default(self) -> str:
        return next(iter(self.methods))


def runner(name: str) -> Callable[..., Any]:
    """The function an entry names (``module:function``)."""
    module, _, function = name.partition(":")
    return getattr(importlib.import_module(module), function)


def _fixed(*names: str) -> Callable[[RunConfig], frozenset[str]]:
    return lambda cfg: frozenset(names)


def _settle_lbgaom(data: dict[str, Any]) -> dict[str, Any]:
    """LBGAOM's evaluations are ~15x cheaper than Layer 2's, so unless the GA's population
    or the budget was set, it gets population 80 and 30 000 evaluations (about a second on
    the chapter 6 paths; with the GA's 40 × 80 some runs stall, docs/decisions.md)."""
    ga, budget = _given(data, "ga"), _given(data, "budget")
    add: dict[str, dict[str, Any]] = {}
    if "population" not in ga:
        add["ga"] = {"population": LBGAOM_POPULATION}
    if "generations" not in ga and "max_evaluations" not in budget:
        add.setdefault("ga", {})["generations"] = 100_000
        add["budget"] = {"max_evaluations": LBGAOM_EVALUATIONS}
    return {**data, **{sec: _with(data[sec], v) if sec in data else v for sec, v in add.items()}}


def _given(data: dict[str, Any], section: str) -> set[str]:
    """The settings of ``section`` that ``data`` (settings being validated) sets."""
    v = data.get(section)
    if isinstance(v, dict):
        return set(v)
    return set(getattr(v, "model_fields_set", ()))


def _with(section: Any, values: dict[str, Any]) -> Any:
    """A section (a dict or a model) with ``values`` added; anything else as it is, for the
    section's own check to name."""
    if isinstance(section, dict):
        return {**section, **values}
    if isinstance(section, BaseModel):
        return section.model_copy(update=values)
    return section


def _path_reads(own: tuple[str, ...], ga: tuple[str, ...] = GA_BUDGET, fitness: bool = True):
    """A path optimiser's reads: the genes and the budget, ``ga``'s settings, the fitness
    (not LBGAOM's: its lines are its own section) and ``own`` sections."""
    return _fixed(*PATH_SEARCH, *ga, *own, *(("fitness",) if fitness else ()))


def _hom_reads(cfg: RunConfig) -> frozenset[str]:
    """HOM inside the GA reads the GA's loop and all of HOM; around a mean path (an ES's
    loop), the budget, the ES and HOM's settings but its mutation's."""
    if cfg.hom.search == "ga":
        return _path_reads(("hom",), GA_LOOP)(cfg)
    mean = (f"hom.{k}" for k in HOMConfig.model_fields if k not in HOM_IN_GA)
    return frozenset((*PATH_SEARCH, "fitness", *GA_BUDGET, "ga.track_truth", "es", *mean))


def _lbgaom_reads(cfg: RunConfig) -> frozenset[str]:
    hom = ("hom",) if cfg.lbgaom.mutation == "hom" else ()
    return _path_reads(("lbgaom", *hom), GA_LOOP, fitness=False)(cfg)


_PATH = ("chromosome", "grid fitness")  # the grid fitness's optimisers
_OPTIMISE = "evoslam.evolve.pipeline:"

PIPELINES: dict[str, Pipeline] = {
    "online": Pipeline(
        "online",
        {  # the front-end's pose search (online/matcher.py); hom first: the default
            name: Method(name, _fixed("online"), () if name == "odometry" else ("online memory",))
            for name in ("hom", "ga", "lbgaom", "rmhc", "odometry")
        },
        "evoslam.online.pipeline:estimate",
    ),
    "path": Pipeline(
        "path",
        {
            "odometry": Method("odometry", _fixed()),  # the baseline every optimiser must beat
            "ga": Method("ga", _path_reads((), ("ga",)), _PATH, _OPTIMISE + "ga", "grid"),
            "hom": Method("hom", _hom_reads, _PATH, _OPTIMISE + "hom", "grid"),
            "rmhc": Method("rmhc", _path_reads(("rmhc",)), _PATH, _OPTIMISE + "rmhc", "grid"),
            "pf": Method("pf", _path_reads(("pf",)), _PATH, _OPTIMISE + "pf", "grid"),
            "de": Method(
                "de",
                _path_reads(("de",), (*GA_BUDGET, "ga.init_spread")),
                _PATH,
                _OPTIMISE + "de",
                "grid",
            ),
            "es": Method("es", _path_reads(("es",)), _PATH, _OPTIMISE + "es", "grid"),
            "lbgaom": Method(
                "lbgaom",
                _lbgaom_reads,
                ("chromosome",),
                _OPTIMISE + "lbgaom",
                "lines",
                _settle_lbgaom,
            ),
        },
        "evoslam.evolve.pipeline:run_path",
    ),
}
"""Every pipeline and its methods."""


def method(cfg: RunConfig) -> Method:
    """The entry of the run ``cfg``'s method on its pipeline."""
    return PIPELINES[cfg.pipeline].methods[cfg.method]


def fitness_name(cfg: RunConfig) -> str:
    """What the run ``cfg``'s path optimiser scores, as its progress and plots say it."""
    return "lines" if method(cfg).fitness == "lines" else f"Layer {cfg.fitness.layer}"


def check_pipeline(name: str) -> None:
    """A ValueError unless ``name`` is a pipeline."""
    if name not in PIPELINES:
        raise ValueError(f"no pipeline {name!r}: evoslam runs {' or '.join(PIPELINES)}")


def check_method(pipeline: str, name: str) -> None:
    """A ValueError unless ``pipeline`` runs the method ``name``, saying which does."""
    check_pipeline(pipeline)
    if name in PIPELINES[pipeline].methods:
        return
    takes = list(PIPELINES[pipeline].methods)
    others = [p for p, e in PIPELINES.items() if name in e.methods]
    what = (
        f"method {name!r} works on the {others[0]} pipeline only"
        if len(others) == 1
        else f"method {name!r} is not one evoslam has"
    )
    raise ValueError(
        f"{what}; the {pipeline} pipeline takes {', '.join(takes[:-1])} or {takes[-1]}"
    )


# ---- which settings a run reads


def used_sections(cfg: RunConfig) -> set[str]:
    """The sections of ``cfg`` that the run it configures reads."""
    return set(RUN_READS) | {k.partition(".")[0] for k in method(cfg).reads(cfg)}


def reads(cfg: RunConfig, key: str) -> bool:
    """Does the run ``cfg`` read the setting ``key`` (``section.name``; a top-level name,
    such as ``seed``, every run reads)?"""
    sec, _, name = key.partition(".")
    if not name or sec in RUN_READS:
        return True
    own = method(cfg).reads(cfg)
    return sec in own or f"{sec}.{name.partition('.')[0]}" in own


def unused_settings(cfg: RunConfig, data: dict[str, Any]) -> list[str]:
    """The settings given in ``data`` (a config file's tables) that the run ``cfg`` does not
    read and that differ from their defaults: a results folder's own ``config.toml`` holds
    every section, at its defaults where the run did not use it, and passes."""
    out: list[str] = []
    for sec, table in upgrade(data)[0].items():
        if not isinstance(table, dict) or not hasattr(cfg, sec):
            continue
        default = flatten(to_toml_dict(type(getattr(cfg, sec))()))
        out += [
            f"{sec}.{k}"
            for k, v in flatten(table).items()
            if not reads(cfg, f"{sec}.{k}")
            and default.get(k) != v
            and not former_default(f"{sec}.{k}", v)
        ]
    return out


def refuse_unused(cfg: RunConfig, names: list[str]) -> None:
    """A ConfigError naming the settings ``names`` (flags, or a file's or a dict's settings
    with where they were given) that the run ``cfg`` would ignore; nothing when none."""
    if not names:
        return
    what = (
        f"{cfg.method} on the {cfg.pipeline} pipeline"
        if cfg.pipeline == "path"
        else "the online pipeline"
    )
    where = (
        "; the online search is set in the settings ([online.front] population, "
        "generations, [online.loop] population, generations, [online.search]; on the "
        "command line through --config FILE)"
        if cfg.pipeline == "online"
        else ""
    )
    one = len(names) == 1
    raise ConfigError(
        f"{', '.join(names)}: {'a setting' if one else 'settings'} that {what} does not use "
        f"(it reads {', '.join(sorted(used_sections(cfg)))}); remove {'it' if one else 'them'}, "
        f"or choose the pipeline or method that uses {'it' if one else 'them'}{where}"
    )
