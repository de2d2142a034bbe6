"""Everything ``evoslam run`` uses (:class:`RunConfig`) and the faults it may inject; which
of its sections a run reads is its method's entry in :mod:`evoslam.config.methods`."""

from __future__ import annotations

from typing import Any

from pydantic import Field, field_validator, model_validator

from evoslam.config.base import _Model
from evoslam.config.methods import PIPELINES, check_method, check_pipeline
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
from evoslam.config.schema import SCHEMA_VERSION, upgrade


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


class RunConfig(_Model):
    """Everything ``evoslam run`` uses."""

    schema_version: int = Field(SCHEMA_VERSION, ge=SCHEMA_VERSION, le=SCHEMA_VERSION)
    """The settings' layout (config/schema.py): a file of an earlier one is read through
    its migrations."""
    method: str = "hom"
    """A method of the pipeline (evoslam/config/methods.py). Default: hom for the online pipeline,
    odometry for the path pipeline."""
    pipeline: str = "online"
    """online or path (evoslam/config/methods.py)."""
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
        """The pipeline's default method when none is given, and the method's own defaults
        where the user set none (its registry entry's ``settle``)."""
        if not isinstance(data, dict):
            return data
        data = upgrade(data)[0]  # settings an earlier version wrote (config.schema)
        pipeline = data.get("pipeline", "online")
        if not isinstance(pipeline, str) or pipeline not in PIPELINES:
            return data  # the field's own check names it
        if data.get("method") is None:
            data = {**data, "method": PIPELINES[pipeline].default}
        if isinstance(data["method"], str):
            check_method(pipeline, data["method"])
            settle = PIPELINES[pipeline].methods[data["method"]].settle
            data = settle(data) if settle else data
        return data

    @field_validator("pipeline")
    @classmethod
    def _known_pipeline(cls, v: str) -> str:
        check_pipeline(v)
        return v

    @model_validator(mode="after")
    def _check_method(self) -> RunConfig:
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
        return self

    def evaluations(self) -> int:
        """The path optimisers' evaluation budget: ``budget.max_evaluations``, else the GA's
        nominal population + generations × (population − elitism)."""
        if self.budget.max_evaluations is not None:
            return self.budget.max_evaluations
        ga = self.ga
        return ga.population + ga.generations * (ga.population - ga.elitism)
