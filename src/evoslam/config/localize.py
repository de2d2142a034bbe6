"""Localisation on a saved map: the settings of :class:`evoslam.Localizer` (``[localize]``
of a TOML file; ``evoslam localize --config FILE``).

Two global searches share one likelihood field and one unit of cost (an *evaluation*: one
pose scored against ``beams`` points): HOM, the thesis' GA whose mutation is a
particle-filter step, and AMCL's Monte Carlo localisation as the baseline."""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import Field, model_validator

from evoslam.config.base import _Model

Positive = Annotated[float, Field(gt=0)]
NonNegative = Annotated[float, Field(ge=0)]
Alpha = Annotated[float, Field(ge=0, le=10)]


class FieldConfig(_Model):
    """The map's likelihood field exp(−d²/2σ²), d the distance to the nearest occupied cell."""

    sigma: float = Field(default=0.1, gt=0, le=5)
    """σ [m] of the tracker's likelihood ..."""
    global_sigma: float = Field(default=0.25, gt=0, le=5)
    """... and of both global searches' (wider: a hypothesis half a metre off still scores)."""
    cap: float = Field(default=2.0, gt=0, le=50)
    """Distances are stored up to this [m]; beyond it a point scores nothing."""


class GlobalConfig(_Model):
    """HOM over (x, y, θ) of the whole map while the pose is unknown (thesis chapter 5):
    2-tournaments, uniform crossover, elitism, and a mutation that draws ``n_mutation``
    particles around each child, spread by its parent's rank, and keeps one by weight."""

    population: int = Field(default=1000, ge=10, le=100_000)
    """Individuals at least, seeded over the map's free space (and, while a pose is
    tracked, the population kept to watch for a better one elsewhere) ..."""
    density: float = Field(default=3.0, ge=0, le=1000)
    """... and this many per m² of it (a search spread over a larger building needs more
    to find the right basin among the free space) ..."""
    max_population: int = Field(default=20_000, ge=10, le=100_000)
    """... up to this many."""
    generations: int = Field(default=1, ge=1, le=100)
    """Generations per scan; between scans every individual moves by the odometry step."""
    n_mutation: int = Field(default=2, ge=1, le=100)
    """Particles drawn around each child; one replaces it."""
    epsilon: float = Field(default=1.0, ge=0, le=100)
    """A child of rank r (1 best) spreads by (epsilon · (1 − r) + sigma_min) × ``spread`` ..."""
    sigma_min: float = Field(default=0.05, ge=0, le=100)
    """... so the best refine and the worst explore."""
    spread: tuple[Positive, Positive] = (1.0, 0.5)
    """The unit of that spread: metres for x and y, radians for θ."""
    tau: float = Field(default=0.5, gt=0)
    """Resampling temperature among a child's particles, in units of their score std."""
    immigrants: float = Field(default=0.1, ge=0, lt=1)
    """Share of the population replaced by fresh uniform samples each scan (the worst),
    so the search never stops looking elsewhere."""
    niche: float = Field(default=0.1, gt=0, le=1)
    """Clearing: share of the population one hypothesis (within ``apart``) may hold for
    selection; the rest of it competes as if it scored 0."""
    informed: float = Field(default=0.8, ge=0, le=1)
    """Share of fresh individuals whose heading lays the scan's wall directions onto the
    map's (one of ``headings`` peaks of the two direction histograms' correlation, either
    way round); the rest draw it uniformly."""
    headings: int = Field(default=4, ge=1, le=90)
    window: int = Field(default=8, ge=1, le=100)
    """The fitness: the last ``window`` scans' points, placed by odometry in the current
    scan's frame, ``beams`` of them evenly — one scan sees too little of a corridor."""
    elites: int = Field(default=8, ge=1, le=10_000)
    """The best individual of each of this many best niches carries over to the next
    generation unchanged (elitism per hypothesis, not for one)."""
    refine: int = Field(default=8, ge=1, le=10_000)
    """Per scan the best of this many best niches climb the tracker's sharp field by
    Gauss–Newton and keep what they found (Lamarckian); they are compared there."""
    iterations: int = Field(default=5, ge=1, le=100)
    """Gauss–Newton steps of that climb."""
    confirm: int = Field(default=8, ge=1, le=1_000)
    """Converged once the best climber has stayed one hypothesis for this many scans ..."""
    accept: float = Field(default=0.6, gt=0, le=1)
    """... with a sharp score (the tracker's measure: mean likelihood) at least this ..."""
    margin: float = Field(default=0.05, ge=0, le=1)
    """... and at least this much above the best climber more than ``apart`` away."""
    apart: float = Field(default=1.0, gt=0)
    """[m] what counts as another hypothesis."""

    @model_validator(mode="after")
    def _sizes(self) -> GlobalConfig:
        if self.population > self.max_population:
            raise ValueError(
                f"population ({self.population}) is above max_population "
                f"({self.max_population}): raise max_population with it"
            )
        return self


class MCLConfig(_Model):
    """AMCL's scheme (Thrun et al., *Probabilistic Robotics*; ROS amcl's defaults): the
    odometry motion model, the likelihood-field beam model (AMCL's 1 + Σ p³), KLD-adaptive
    resampling and random injection when the average likelihood falls."""

    min_particles: int = Field(default=500, ge=1, le=1_000_000)
    max_particles: int = Field(default=20_000, ge=1, le=1_000_000)
    """The global start draws this many over free space."""
    kld_err: float = Field(default=0.01, gt=0, lt=1)
    kld_z: float = Field(default=0.99, gt=0.5, lt=1)
    bin_xy: float = Field(default=0.5, gt=0)
    bin_theta: float = Field(default=math.radians(10), gt=0)
    z_hit: float = Field(default=0.95, ge=0, le=1)
    z_rand: float = Field(default=0.05, ge=0, le=1)
    alpha_slow: float = Field(default=0.001, ge=0, le=1)
    alpha_fast: float = Field(default=0.1, ge=0, le=1)

    @model_validator(mode="after")
    def _counts(self) -> MCLConfig:
        if self.min_particles > self.max_particles:
            raise ValueError(
                f"min_particles ({self.min_particles}) is above max_particles "
                f"({self.max_particles})"
            )
        return self


class TrackConfig(_Model):
    """Once converged: each scan matched from the odometry's prediction on the map."""

    beams: int = Field(default=360, ge=10, le=100_000)
    """Points of a scan the tracker matches (evenly along the scan)."""
    window: tuple[Positive, Positive] = (0.3, 0.15)
    """Half-widths [m, rad] of the pose search around the prediction."""
    population: int = Field(default=16, ge=2, le=10_000)
    generations: int = Field(default=4, ge=0, le=100)
    iterations: int = Field(default=10, ge=0, le=100)
    """Gauss–Newton steps after the search."""
    prior: float = Field(default=0.01, ge=0)
    """Weight of the odometry prediction in the match (as ``online.front.motion_prior``:
    w / 2σ² per unit of squared deviation), so that a corridor does not let it slide ..."""
    odom_noise: tuple[Positive, NonNegative, Positive, NonNegative] = (0.02, 0.1, 0.02, 0.1)
    """... with σ_xy = a + b·travel and σ_θ = c + d·|turn| of the step (as
    ``online.motion.odom_noise``)."""
    lost: float = Field(default=0.25, ge=0, le=1)
    """A match scoring below this (mean likelihood) disagrees with the map, and so does one
    below ``drop`` × the median of the last ``typical`` matches that agreed (a wrong pose
    among a building's walls still scores about half of a right one's) ..."""
    drop: float = Field(default=0.7, gt=0, le=1)
    settled: int = Field(default=3, ge=1, le=100_000)
    """(the drop counts once this many matches have agreed: few, as a sparse log's scans
    are metres apart and a kidnapping soon after a convergence must not wait for many)"""
    typical: int = Field(default=50, ge=1, le=100_000)
    lost_after: int = Field(default=5, ge=1, le=10_000)
    """... and this many in a row mean the pose is lost: the global search starts again."""
    stall: int = Field(default=10, ge=0, le=100_000)
    """hom: a scan whose odometry repeats the last reading exactly (odometry that stalled
    while the robot moved, to catch up later in one step; or a robot standing still) is
    matched from the tracked pose's own last motion, and the step that catches up is applied
    from the pose before the stall; for at most this many scans in a row (0: never)."""
    verify_every: int = Field(default=2, ge=1, le=10_000)
    """hom: while tracking, one generation of the global search every this many scans; a
    hypothesis elsewhere ahead of the tracked pose by ``hom.margin`` for ``hom.confirm``
    of them in a row, as one place moved as the tracked pose moved, takes over."""


class LocalizeConfig(_Model):
    """Settings of :class:`evoslam.Localizer` and ``evoslam localize``."""

    method: Literal["hom", "mcl"] = "hom"
    """The global search: ``hom`` (the thesis' hybrid) or ``mcl`` (AMCL's, the baseline)."""
    seed: int = Field(default=1, ge=0, le=2**32 - 1)
    beams: int = Field(default=90, ge=4, le=10_000)
    """Points of a scan (or of the HOM window) one evaluation scores, for both searches."""
    odometry_noise: tuple[Alpha, Alpha, Alpha, Alpha] = (0.2, 0.2, 0.2, 0.2)
    """MCL moves its particles by odometry with AMCL's noise model: rotation from rotation,
    rotation from translation, translation from translation, translation from rotation (the
    α1–α4 of *Probabilistic Robotics*, as ROS amcl reads them). HOM moves its population
    without noise: its mutation is the particle-filter step."""
    jump: float = Field(default=2.0, gt=0)
    """[m] an odometry step longer than this (or turning over 1 rad) does not carry the
    last scans into the next one's HOM window."""
    min_range: float = Field(default=0.05, ge=0)
    max_range: float = Field(default=30.0, gt=0)
    """Returns beyond this [m] are not used."""
    field: FieldConfig = FieldConfig()
    hom: GlobalConfig = GlobalConfig()
    mcl: MCLConfig = MCLConfig()
    track: TrackConfig = TrackConfig()

    @model_validator(mode="after")
    def _consistent(self) -> LocalizeConfig:
        if self.track.settled > self.track.typical:
            raise ValueError(
                f"track.settled ({self.track.settled}) is above track.typical "
                f"({self.track.typical}), the matches it is counted among"
            )
        if self.min_range >= self.max_range:
            raise ValueError(
                f"min_range ({self.min_range:g} m) is not below max_range ({self.max_range:g} m)"
            )
        return self
