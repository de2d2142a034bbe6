"""Everything ``evoslam run`` uses (:class:`RunConfig`), the faults it may inject, and
which of its sections a run reads."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import Field, model_validator

from evoslam.config.base import _Model, flatten, to_toml_dict
from evoslam.config.legacy import FORMER_DEFAULTS, migrate
from evoslam.config.online import OnlineConfig
from evoslam.config.path import (
    BudgetConfig,
    ChromosomeConfig,
    DEConfig,
    ESConfig,
    FitnessConfig,
    GAConfig,
    GridConfig,
    HOMConfig,
    LBGAOMConfig,
    LogConfig,
    PFConfig,
    RMHCConfig,
)
from evoslam.errors import ConfigError


class FaultConfig(_Model):
    """Faults injected into a run, to measure what it survives (default: none). The faults'
    random choices come from their own streams spawned from the run's seed, so the method's
    own random choices are the same with and without them."""

    false_loops: float = Field(default=0.0, ge=0, le=10)
    """False loop closures added, as a share of the accepted ones: whenever the accepted
    closures reach another 1/share, a constraint between the current scan and a random
    finished submap at least ``false_loop_distance`` away (in the current estimate) is sent
    through the same verification and back-end, with a plausible-looking pose (somewhere in
    that submap, any heading) and a real closure's covariance (online pipeline only)."""
    false_loop_distance: float = Field(default=10.0, gt=0)
    """How far apart [m] the two places of a false loop closure are at least."""
    dropout: float = Field(default=0.0, ge=0, lt=1)
    """Share of the readings removed at random (made invalid: neither hit nor free)."""
    slip: int = Field(default=0, ge=0, le=10_000)
    """Odometry slip bursts added at random times: during ``slip_duration`` the odometry
    gains up to ``slip_distance`` of travel and ``slip_turn`` of turning that did not happen
    (random signs, at least half of each), which every later odometry pose keeps."""
    slip_distance: float = Field(default=0.5, ge=0)
    slip_turn: float = Field(default=0.2, ge=0)
    slip_duration: float = Field(default=1.0, gt=0)


LBGAOM_POPULATION = 80
LBGAOM_EVALUATIONS = 30_000


class RunConfig(_Model):
    """Everything ``evoslam run`` uses."""

    method: Literal["odometry", "ga", "hom", "rmhc", "pf", "de", "es", "lbgaom"] = "hom"
    """Default: hom for the online pipeline, odometry for the path pipeline."""
    pipeline: Literal["online", "path"] = "online"
    seed: int = Field(1, ge=0, lt=2**63)
    threads: int = Field(0, ge=0, le=4_096)
    """Cores a run keeps busy (numba's threads and evoslam's worker processes); 0: all that
    numba may use (``NUMBA_NUM_THREADS``, by default every core); more than that: that
    many, no more."""
    log: LogConfig = LogConfig()
    grid: GridConfig = GridConfig()
    fitness: FitnessConfig = FitnessConfig()
    chromosome: ChromosomeConfig = ChromosomeConfig()
    budget: BudgetConfig = BudgetConfig()
    ga: GAConfig = GAConfig()
    hom: HOMConfig = HOMConfig()
    rmhc: RMHCConfig = RMHCConfig()
    pf: PFConfig = PFConfig()
    de: DEConfig = DEConfig()
    es: ESConfig = ESConfig()
    lbgaom: LBGAOMConfig = LBGAOMConfig()
    online: OnlineConfig = OnlineConfig()
    faults: FaultConfig = FaultConfig()

    @model_validator(mode="before")
    @classmethod
    def _default_method(cls, data: Any) -> Any:
        if isinstance(data, dict):
            data = migrate(data)[0]  # settings of earlier versions (config.legacy)
        if isinstance(data, dict) and data.get("method") is None:
            data = {**data, "method": "odometry" if data.get("pipeline") == "path" else "hom"}
        return data

    @model_validator(mode="after")
    def _check_method(self) -> RunConfig:
        if self.pipeline == "online" and self.method in ("pf", "de", "es"):
            raise ValueError(
                f"method {self.method!r} works on the path pipeline only; the "
                "online pipeline takes hom, ga, lbgaom, rmhc or odometry"
            )
        if self.faults.false_loops and (
            self.pipeline != "online" or self.method == "odometry" or not self.online.loop.enabled
        ):
            raise ValueError(
                "faults.false_loops needs loop closure: the online pipeline with "
                "a matching method (not odometry) and online.loop.enabled = true"
            )
        if self.hom.search == "mean" and (self.pipeline != "path" or self.method != "hom"):
            raise ValueError(
                "hom.search = 'mean' applies to --method hom on the path pipeline "
                "only; elsewhere HOM's mutation runs inside the GA (search 'ga')"
            )
        if self.pipeline == "path" and self.method == "lbgaom":
            self._lbgaom_budget()
        return self

    def _lbgaom_budget(self) -> None:
        """LBGAOM's evaluations are ~15x cheaper than Layer 2's, so unless the GA's population
        or the budget was set, it gets population 80 and 30 000 evaluations (about a second
        on the chapter 6 paths; with the GA's 40 × 80 some runs stall, docs/decisions.md).
        The values are written into the settings, so a saved config.toml reproduces the run."""
        if "population" not in self.ga.model_fields_set:
            object.__setattr__(
                self, "ga", self.ga.model_copy(update={"population": LBGAOM_POPULATION})
            )
        if "generations" not in self.ga.model_fields_set and (
            "max_evaluations" not in self.budget.model_fields_set
        ):
            object.__setattr__(self, "ga", self.ga.model_copy(update={"generations": 100_000}))
            object.__setattr__(
                self,
                "budget",
                self.budget.model_copy(update={"max_evaluations": LBGAOM_EVALUATIONS}),
            )

    def evaluations(self) -> int:
        """The path optimisers' evaluation budget: ``budget.max_evaluations``, else the GA's
        nominal population + generations × (population − elitism)."""
        if self.budget.max_evaluations is not None:
            return self.budget.max_evaluations
        ga = self.ga
        return ga.population + ga.generations * (ga.population - ga.elitism)


# ``ga`` settings only some path methods read; every other ``ga`` setting (population,
# generations, elitism) every path method but raw odometry reads (the budget's default)
GA_READERS: dict[str, tuple[str, ...]] = {
    "p_crossover": ("ga", "hom", "lbgaom"),
    "p_mutation": ("ga", "hom", "lbgaom"),
    "q": ("ga", "hom", "lbgaom"),
    "crossover": ("ga", "hom", "lbgaom"),
    "mutation_step": ("ga",),  # the fixed mutation's: HOM and LBGAOM bring their own
    "init_spread": ("ga", "hom", "lbgaom", "de"),
    "track_truth": ("ga", "hom", "lbgaom"),
}
# HOM's settings that its particle-filter mutation inside the GA reads, which HOM around a
# mean path (``search = "mean"``) does not
HOM_IN_GA = ("n_mutation", "tau", "keep_parent", "p_individual", "p_window")


def used_sections(cfg: RunConfig) -> set[str]:
    """The sections of ``cfg`` that the run it configures reads: the log, the map's grid and
    the faults always; ``online`` on the online pipeline; on the path pipeline, unless the
    method is odometry, the chromosome, the budget and the GA's population (``ga``), the
    fitness (not LBGAOM's, which
    is its own section) and the optimiser's own sections."""
    used = {"log", "grid", "faults"}
    if cfg.pipeline == "online":
        return used | {"online"}
    m = cfg.method
    if m == "odometry":
        return used
    used |= {"chromosome", "budget", "ga"}
    if m != "lbgaom":
        used.add("fitness")
    if m in ("rmhc", "pf", "de", "es", "lbgaom"):
        used.add(m)
    if m == "hom" or (m == "lbgaom" and cfg.lbgaom.mutation == "hom"):
        used.add("hom")
    if m == "hom" and cfg.hom.search == "mean":
        used.add("es")
    return used


def reads(cfg: RunConfig, key: str, used: set[str] | None = None) -> bool:
    """Does the run ``cfg`` read the setting ``key`` (``section.name``; a top-level name,
    such as ``seed``, every run reads)?"""
    sec, _, name = key.partition(".")
    if not name:
        return True
    if sec not in (used_sections(cfg) if used is None else used):
        return False
    in_ga = cfg.method != "hom" or cfg.hom.search == "ga"  # the GA's own loop runs
    if sec == "ga" and name in GA_READERS:
        return cfg.method in GA_READERS[name] and (in_ga or name == "track_truth")
    if sec == "hom" and name in HOM_IN_GA:
        return cfg.method == "lbgaom" or in_ga
    return True


def unused_settings(cfg: RunConfig, data: dict[str, Any]) -> list[str]:
    """The settings given in ``data`` (a config file's tables) that the run ``cfg`` does not
    read and that differ from their defaults: a results folder's own ``config.toml`` holds
    every section, at its defaults where the run did not use it, and passes."""
    used = used_sections(cfg)
    out: list[str] = []
    for sec, table in migrate(data)[0].items():
        if not isinstance(table, dict) or not hasattr(cfg, sec):
            continue
        default = flatten(to_toml_dict(type(getattr(cfg, sec))()))
        out += [
            f"{sec}.{k}"
            for k, v in flatten(table).items()
            if not reads(cfg, f"{sec}.{k}", used)
            and default.get(k) != v
            and v not in FORMER_DEFAULTS.get(f"{sec}.{k}", ())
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
