"""The pipelines and methods ``evoslam run`` runs, each declared once.

An entry says which settings its run reads (whole sections, or single settings of a section
it shares), what it checks before any work (its own memory estimate among them), what it
sets where the user set nothing, and how it runs. :class:`~evoslam.config.RunConfig`
takes its pipeline and method names, and their defaults, from :data:`PIPELINES`; the check
that a run reads every setting it is given (:func:`reads`, :func:`refuse_unused`), the
check before any work (:func:`evoslam.run.check_ready`) and the run itself
(:func:`evoslam.run.estimate`, :func:`evoslam.evolve.pipeline.optimise`) look the entry up.

Adding a method is one entry here and its module (with its settings' model, if it has
settings). The runners import their modules when they run, so the settings stay light.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from evoslam.config.base import flatten, to_toml_dict
from evoslam.config.path import HOMConfig
from evoslam.config.schema import former_default, upgrade
from evoslam.errors import ConfigError, InputError

if TYPE_CHECKING:
    from evoslam.config.run import RunConfig
    from evoslam.evolve.chromosome import PathChromosome
    from evoslam.evolve.ga import GAResult, Initial, Track
    from evoslam.log import Log

Check = Callable[["Log", "RunConfig", float], None]
"""A check before any work: the log, the settings, how far the laser reaches [m]."""
Optimiser = Callable[["RunConfig", "Search"], "GAResult"]
"""A path optimiser: the settings and what it searches with (:class:`Search`)."""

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
    :data:`RUN_READS`, given the settings; ``checks``: run before any work; ``optimise``
    and ``fitness``: a path optimiser and what it scores (None: raw odometry); ``settle``:
    the method's own defaults, written into the settings where the user set none (so a
    saved config.toml reproduces the run)."""

    name: str
    reads: Callable[[RunConfig], frozenset[str]]
    checks: tuple[Check, ...] = ()
    optimise: Optimiser | None = None
    fitness: Literal["grid", "lines"] | None = None
    settle: Callable[[dict[str, Any]], dict[str, Any]] | None = None


@dataclass(frozen=True)
class Pipeline:
    """A pipeline: its methods (the first is its default) and its runner, which returns
    the poses, what the run did and the search's history per generation."""

    name: str
    methods: dict[str, Method] = field(repr=False)
    run: Callable[..., tuple[Any, Any, list[dict[str, Any]]]] = field(repr=False)

    @property
    def default(self) -> str:
        return next(iter(self.methods))


def _fixed(*names: str) -> Callable[[RunConfig], frozenset[str]]:
    return lambda cfg: frozenset(names)


# ---- the checks before any work


def _time_ordered(log: Log, cfg: RunConfig, reach: float) -> None:
    """The path optimisers' chromosome: odometry in time order, segments that fit."""
    from evoslam.evolve.chromosome import PathChromosome

    log.check_time_order("the path pipeline's optimisers")
    PathChromosome.from_odometry(log.odom, cfg.chromosome, log.source)


def _grid_fitness(log: Log, cfg: RunConfig, reach: float) -> None:
    """Layer 1 / 2's fitness: returns to score, and one grid per individual scored at once
    (one per thread) that fits in memory."""
    from evoslam import parallel
    from evoslam.limits import COUNTS, check_extent

    f = cfg.fitness
    rs = log.ranges[:, :: f.beam_stride]  # the beams the fitness uses, as it tells a return
    hit = (rs > 0) & (rs < log.max_range) & (rs <= (f.hit_range or np.inf))
    if not np.any(hit):  # raw odometry's map would score 0/0
        raise InputError(
            "no laser returns among the beams the fitness uses (every reading a "
            "no-return, invalid, or beyond fitness.hit_range): the path fitness has no "
            "map to score",
            log.source,
        )
    check_extent(
        log.odom[:, :2],
        reach,
        1.0,
        f.resolution,
        f"{log.source}: the fitness grids at fitness.resolution {f.resolution:g} m",
        COUNTS * parallel.threads(),
    )


def _online_memory(log: Log, cfg: RunConfig, reach: float) -> None:
    """The online pipeline's grids: its submaps (up to 3 active, field and counts), and
    its final field (tiles within the laser's reach of the odometry's path)."""
    from evoslam import parallel
    from evoslam.limits import RETURN_BYTES, check_along, check_grid
    from evoslam.online.refine import CROP_CELLS, PAD
    from evoslam.online.tiles import tile_bytes, tile_cells

    oc = cfg.online
    n = oc.submap.size / oc.submap.resolution
    check_grid(
        (n, n),
        f"a submap of {oc.submap.size:g} m at online.submap.resolution {oc.submap.resolution:g} m",
        3 * 12,
    )
    res, seen = oc.submap.resolution, min(reach, oc.scan.max_range + 1.0)
    crop = max(CROP_CELLS, (2 * (seen + PAD) / res) ** 2) * 4 * parallel.threads()
    check_along(
        log.odom[:, :2],
        seen,
        tile_cells(res) * res,
        tile_bytes(res),
        log.ranges.size * RETURN_BYTES + crop,
        f"{log.source}: the final field at online.submap.resolution {res:g} m",
    )


# ---- the path optimisers (the thesis' and the baselines)


@dataclass(frozen=True)
class Search:
    """What a path optimiser searches with: the chromosome, the fitness, the run's random
    generator, and the GA family's hooks (``track``: values per generation; ``initial``:
    the first population)."""

    chrom: PathChromosome
    fitness: Any
    rng: np.random.Generator
    progress: Any = None
    track: Track | None = None
    initial: Initial | None = None


def _ga(cfg: RunConfig, s: Search, mutation: Any = None) -> GAResult:
    from evoslam.evolve.ga import run_ga

    budget = cfg.budget.max_evaluations
    return run_ga(
        s.chrom, s.fitness, cfg.ga, s.rng, s.progress, mutation, s.track, s.initial, budget
    )


def _hom(cfg: RunConfig, s: Search) -> GAResult:
    from evoslam.evolve.hom import hom_mutation, run_hom_mean

    if cfg.hom.search == "mean":
        if s.initial is not None:
            raise ValueError("hom.search = 'mean' starts from raw odometry: no initial hook")
        n = cfg.evaluations()
        return run_hom_mean(s.chrom, s.fitness, n, cfg.hom, cfg.es, s.rng, s.progress, s.track)
    return _ga(cfg, s, hom_mutation(cfg.hom, cfg.ga.p_mutation, s.chrom.bounds))


def _lbgaom(cfg: RunConfig, s: Search) -> GAResult:
    from evoslam.evolve.core import GaussianMutation
    from evoslam.evolve.hom import hom_mutation

    lb, bounds = cfg.lbgaom, s.chrom.bounds
    mutation = (
        hom_mutation(cfg.hom, cfg.ga.p_mutation, bounds)
        if lb.mutation == "hom"
        else GaussianMutation(cfg.ga.p_mutation, lb.sigma, bounds)
    )
    return _ga(cfg, s, mutation)


def _baseline(name: str, *sections: str) -> Optimiser:
    """A baseline optimiser of :mod:`evoslam.evolve.baselines` (``run_<name>``) on the
    evaluation budget and its ``sections`` of the settings (default: its own)."""

    def optimise(cfg: RunConfig, s: Search) -> GAResult:
        from evoslam.evolve import baselines

        own = [getattr(cfg, sec) for sec in sections or (name,)]
        run = getattr(baselines, f"run_{name}")
        return run(s.chrom, s.fitness, cfg.evaluations(), *own, s.rng, s.progress)

    return optimise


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
    return {**data, **{sec: _with(data.get(sec), v) for sec, v in add.items()}}


def _given(data: dict[str, Any], section: str) -> set[str]:
    """The settings of ``section`` that ``data`` (settings being validated) sets."""
    v = data.get(section)
    if isinstance(v, dict):
        return set(v)
    return set(getattr(v, "model_fields_set", ()))


def _with(section: Any, values: dict[str, Any]) -> Any:
    """A section (a dict, a model or nothing) with ``values`` added."""
    if section is None:
        return values
    if isinstance(section, dict):
        return {**section, **values}
    return section.model_copy(update=values)


def _path_reads(own: tuple[str, ...], ga: tuple[str, ...] = GA_BUDGET, fitness: bool = True):
    """A path optimiser's reads: the genes and the budget, ``ga``'s settings, the fitness
    (not LBGAOM's: its lines are its own section) and ``own`` sections."""
    names = frozenset((*PATH_SEARCH, *ga, *own, *(("fitness",) if fitness else ())))
    return lambda cfg: names


def _hom_reads(cfg: RunConfig) -> frozenset[str]:
    """HOM inside the GA reads the GA's loop and all of HOM; around a mean path (an ES's
    loop), the budget, the ES and HOM's settings but its mutation's."""
    if cfg.hom.search == "ga":
        return frozenset((*PATH_SEARCH, "fitness", *GA_LOOP, "hom"))
    mean = (f"hom.{k}" for k in HOMConfig.model_fields if k not in HOM_IN_GA)
    return frozenset((*PATH_SEARCH, "fitness", *GA_BUDGET, "ga.track_truth", "es", *mean))


def _lbgaom_reads(cfg: RunConfig) -> frozenset[str]:
    hom = ("hom",) if cfg.lbgaom.mutation == "hom" else ()
    return _path_reads(("lbgaom", *hom), GA_LOOP, fitness=False)(cfg)


def _online_run(log: Log, cfg: RunConfig, progress: Any, truth: Any) -> tuple[Any, Any, list]:
    from evoslam.online.pipeline import run_online

    poses, info = run_online(log, cfg, progress)
    return poses, info, []


def _path_run(log: Log, cfg: RunConfig, progress: Any, truth: Any) -> tuple[Any, Any, list]:
    from evoslam.evolve.pipeline import run_path

    return run_path(log, cfg, progress, truth)


_ONLINE = (_online_memory,)
_PATH = (_time_ordered,)

PIPELINES: dict[str, Pipeline] = {
    "online": Pipeline(
        "online",
        {  # the front-end's pose search (online/matcher.py); hom first: the default
            name: Method(name, _fixed("online"), () if name == "odometry" else _ONLINE)
            for name in ("hom", "ga", "lbgaom", "rmhc", "odometry")
        },
        _online_run,
    ),
    "path": Pipeline(
        "path",
        {
            "odometry": Method("odometry", _fixed()),  # the baseline every optimiser must beat
            "ga": Method("ga", _path_reads((), ("ga",)), (*_PATH, _grid_fitness), _ga, "grid"),
            "hom": Method("hom", _hom_reads, (*_PATH, _grid_fitness), _hom, "grid"),
            "rmhc": Method(
                "rmhc", _path_reads(("rmhc",)), (*_PATH, _grid_fitness), _baseline("rmhc"), "grid"
            ),
            "pf": Method(
                "pf", _path_reads(("pf",)), (*_PATH, _grid_fitness), _baseline("pf"), "grid"
            ),
            "de": Method(
                "de",
                _path_reads(("de",), (*GA_BUDGET, "ga.init_spread")),
                (*_PATH, _grid_fitness),
                _baseline("de", "ga", "de"),
                "grid",
            ),
            "es": Method(
                "es", _path_reads(("es",)), (*_PATH, _grid_fitness), _baseline("es"), "grid"
            ),
            "lbgaom": Method("lbgaom", _lbgaom_reads, _PATH, _lbgaom, "lines", _settle_lbgaom),
        },
        _path_run,
    ),
}
"""Every pipeline and its methods."""


def method(cfg: RunConfig) -> Method:
    """The entry of the run ``cfg``'s method on its pipeline."""
    return PIPELINES[cfg.pipeline].methods[cfg.method]


def fitness_name(cfg: RunConfig) -> str:
    """What the run ``cfg``'s path optimiser scores, as its progress and plots say it."""
    return "lines" if method(cfg).fitness == "lines" else f"Layer {cfg.fitness.layer}"


def check_method(pipeline: str, name: str) -> None:
    """A ValueError unless ``pipeline`` runs the method ``name``, saying which does."""
    if pipeline not in PIPELINES:
        raise ValueError(f"no pipeline {pipeline!r}: evoslam runs {' or '.join(PIPELINES)}")
    if name in PIPELINES[pipeline].methods:
        return
    takes = list(PIPELINES[pipeline].methods)
    others = [p for p, e in PIPELINES.items() if name in e.methods]
    what = (
        f"method {name!r} works on the {others[0]} pipeline only"
        if len(others) == 1
        else f"no method {name!r}"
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
