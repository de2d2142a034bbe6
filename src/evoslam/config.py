"""Settings as pydantic models with defaults; a TOML file overrides any subset.

Precedence: defaults < ``--config FILE`` < command-line flags. The settings
actually used are written as ``config.toml`` next to every result.
"""

from __future__ import annotations

import math
import tomllib
import typing
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from evoslam.errors import ConfigError, InputError
from evoslam.io.files import is_number, read_text

FLOAT_LIMIT = 1e9


def _number_kinds(annotation: Any) -> set[type]:
    """The number types (int, float) a setting's annotation admits, tuples' elements
    included; empty for booleans, strings, literals and sections."""
    if annotation in (int, float):
        return {annotation}
    if typing.get_origin(annotation) is Literal:
        return set()
    out: set[type] = set()
    for arg in typing.get_args(annotation):
        out |= _number_kinds(arg)
    return out


class _Model(BaseModel):
    # no setting is infinite or NaN: a limit that is never reached is not a setting, and
    # config.toml (TOML has no inf in every reader) must hold every setting of a run
    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False)

    @model_validator(mode="before")
    @classmethod
    def _plausible_numbers(cls, data: Any) -> Any:
        """``true`` is not a number (pydantic would read it as 1 in a number setting), and no
        real-valued setting — lengths, angles, times, weights, probabilities — lies beyond
        ``FLOAT_LIMIT`` or, unless 0, below ``1 / FLOAT_LIMIT`` in magnitude (1e300 or 1e-300
        overflow the arithmetic that uses them)."""
        if not isinstance(data, dict):
            return data
        for key, value in data.items():
            f = cls.model_fields.get(key)
            if f is None:
                continue
            kinds = _number_kinds(f.annotation)
            if not kinds:
                continue
            for v in value if isinstance(value, list | tuple) else [value]:
                if isinstance(v, bool):
                    raise ValueError(f"{key}: {str(v).lower()} is not a number")
                if isinstance(v, str):  # e.g. from --set: only what a log would write
                    if not is_number(v.strip()):
                        raise ValueError(f"{key}: {v!r} is not a number")
                    v = float(v)
                if not isinstance(v, int | float):
                    continue
                try:
                    fv = float(v)
                except OverflowError:
                    raise ValueError(f"{key}: a number of {len(str(v))} digits is out of "
                                     "range") from None
                if float in kinds and math.isfinite(fv) and (
                        abs(fv) > FLOAT_LIMIT or 0 < abs(fv) < 1 / FLOAT_LIMIT):
                    raise ValueError(f"{key}: {fv:g} is outside the plausible range "
                                     f"[{1 / FLOAT_LIMIT:g}, {FLOAT_LIMIT:g}] in magnitude")
        return data


class LogConfig(_Model):
    """How a log is read."""

    beams: Literal["carmen", "centered"] = "carmen"
    """FLASER beam-angle convention (see evoslam.io.carmen)."""
    laser: str | None = None
    """CARMEN laser message type to use (default: first of ROBOTLASER1, FLASER, RAWLASER1, ...)."""
    max_range: float | None = Field(default=None, gt=0, le=1000)
    """Override the log's (or inferred) maximum range [m]."""
    scan_topic: str | None = None
    odom_topic: str | None = None


class GridConfig(_Model):
    """Occupancy grid rendering."""

    resolution: float = Field(default=0.05, gt=0)
    beam_stride: int = Field(default=1, ge=1, le=1_000)
    """Use every k-th beam."""
    free_range: float = Field(default=8.0, gt=0, le=1000)
    """No-return readings mark free space up to this range only [m]."""
    hit_range: float | None = Field(default=None, gt=0, le=1000)
    """Ignore returns farther than this [m] (None: use all)."""
    l_occ: float = 0.85
    """Log-odds added per hit."""
    l_free: float = -0.4
    """Log-odds added per miss."""
    margin: float = Field(default=1.0, ge=0)
    """Border around the data [m]."""


class FitnessConfig(_Model):
    """Map fitness of a candidate path: Layer 1 or Layer 2."""

    layer: Literal[1, 2] = 2
    w1: float = Field(default=0.5, ge=0)
    """Layer 2 weight of f1 = F1 / F1(raw odometry) (compactness)."""
    w2: float = Field(default=0.5, ge=0)
    """Layer 2 weight of f2 = 1 − Σmin(H, M) / ΣH (consistency)."""
    resolution: float = Field(default=0.1, gt=0)
    """Cell size of the fitness grid [m] (coarser than the output map, for speed)."""
    beam_stride: int = Field(default=4, ge=1, le=1_000)
    """Use every k-th beam."""
    free_samples: int = Field(default=4, ge=0, le=1_000)
    """Free-space points per beam; 0 traces every cell of every beam (exact, slower)."""
    free_range: float = Field(default=8.0, gt=0, le=1000)
    """No-return readings give free space up to this range [m]."""
    hit_range: float | None = Field(default=None, gt=0, le=1000)
    """Ignore returns farther than this [m]."""


class GAConfig(_Model):
    """The original path GA, under the thesis' parameter names."""

    population: int = Field(default=40, ge=2, le=100_000)
    generations: int = Field(default=80, ge=1, le=10_000_000)
    p_crossover: float = Field(default=0.8, ge=0, le=1)
    p_mutation: float = Field(default=0.05, ge=0, le=1)
    q: int = Field(default=3, ge=1, le=1_000)
    """Tournament size."""
    crossover: Literal["uniform", "one_point", "two_point"] = "uniform"
    elitism: int = Field(default=1, ge=0, le=100_000)
    """Best individuals copied unchanged into the next generation."""
    segment_length: float = Field(default=2.0, gt=0)
    """Odometry trace is cut into segments of this travelled distance [m]."""
    bound_distance: float = Field(default=0.04, gt=0, lt=1)
    """Bound of the distance gene: a fraction of the segment's travelled distance."""
    bound_heading: float = Field(default=0.0174533, gt=0)
    """Bound of the heading gene per segment [rad] (default 1°)."""
    bound_heading_turn: float = Field(default=0.03, ge=0)
    """Extra heading bound per radian the segment turns (rotation noise grows with turning)."""
    track_truth: bool = False
    """With a known true path: record the best path's ATE and the wall time at every
    generation (GA, HOM, LBGAOM), to measure the time to reach an accuracy."""
    mutation_step: float = Field(default=0.25, gt=0)
    """Fixed mutation value δ as a fraction of the gene's bound."""
    init_spread: float = Field(default=0.5, ge=0, le=1)
    """Initial genes uniform in ±init_spread × bound (individual 0 is raw odometry)."""
    max_evaluations: int | None = Field(default=None, ge=1, le=10**10)
    """Stop once this many paths were scored: the equal budget of every path optimiser (GA,
    HOM, RMHC, PF, DE). None: the GA's nominal population + generations × (population −
    elitism)."""

    @model_validator(mode="after")
    def _check(self) -> GAConfig:
        if self.q > self.population:
            raise ValueError(f"q = {self.q} is larger than the population ({self.population})")
        if self.elitism >= self.population:
            raise ValueError(f"elitism = {self.elitism} must be below the population "
                             f"({self.population})")
        return self


class HOMConfig(_Model):
    """HOM's particle-filter mutation (thesis chapter 5)."""

    epsilon: float = Field(default=0.25, ge=0)
    """Spread of the worst-ranked individual's particles, as a fraction of the gene bound."""
    n_mutation: int = Field(default=2, ge=1, le=1_000)
    """Nmutation: particles drawn per mutated individual (all scored in one batch)."""
    sigma_min: float = Field(default=0.25, ge=0)
    """Spread of the best-ranked individual's particles, as a fraction of the bound."""
    tau: float = Field(default=0.5, gt=0)
    """Resampling temperature, in units of the particles' fitness standard deviation."""
    keep_parent: bool = False
    """The unmutated individual is particle 0 (mutation then never makes it worse)."""
    p_individual: float = Field(default=1.0, ge=0, le=1)
    """Probability that a child is mutated at all (its genes then each with p_mutation)."""
    p_window: float = Field(default=1.0, ge=0, le=1)
    """Share of mutated children whose particles move a drift window; the others move the
    genes chosen with p_mutation independently."""
    window: float = Field(default=0.25, ge=0, le=1)
    """0: the genes chosen with p_mutation get independent noise. > 0: the particles move a
    window of consecutive segments from a random point of the path by one common offset per
    gene kind (a drift correction); its length is log-uniform from 1 segment to this
    fraction of the path's segments."""
    window_scale: float = Field(default=0.5, ge=0, le=1)
    """A drift window of w segments divides the spread of its fine particles by
    w^window_scale; the others keep the per-segment spread, whose total correction grows with
    w. 0.5: the fine particles' total grows like a random walk's."""
    fine_share: float = Field(default=0.5, ge=0, le=1)
    """Share of a drift window's particles (by coin per particle) that are fine."""
    search: Literal["ga", "mean"] = "ga"
    """Around what the particles are drawn (path pipeline). "ga": every child of the GA's
    population (the thesis: tournament, crossover, this mutation). "mean" (experimental,
    chapter 5 page): one recombined mean path, which moves to the weighted mean of its best
    particles, with the step-size and per-gene variance adaptation of a separable CMA-ES
    (``es.offspring`` particles per iteration); only the GA's evaluation budget applies."""
    inject: float = Field(default=0.25, ge=0, le=1)
    """``search = "mean"``: share of the particles that are drift particles; the others are
    the ES's Gaussian ones."""


class RMHCConfig(_Model):
    """Random-mutation hill climbing (as BreezySLAM/CoreSLAM search poses)."""

    batch: int = Field(default=8, ge=1, le=100_000)
    """Mutants of the current path scored per step (one batched call); the best replaces it
    when it is at least as fit."""
    sigma: float = Field(default=0.25, gt=0)
    """Gaussian step as a fraction of each gene's bound."""
    p_gene: float = Field(default=0.05, gt=0, le=1)
    """Probability that a gene is changed in a mutant (at least one is)."""


class PFConfig(_Model):
    """A plain particle filter over the path: segment by segment, predict, weight, resample."""

    particles: int | None = Field(default=None, ge=2, le=100_000)
    """Particles (None: the budget divided by the number of segments)."""
    sigma: float = Field(default=0.5, gt=0)
    """Prediction noise as a fraction of each gene's bound (the odometry noise model)."""
    tau: float = Field(default=0.5, gt=0)
    """Weighting temperature, in units of the particles' fitness standard deviation."""


class DEConfig(_Model):
    """Differential evolution DE/rand/1/bin (Moreno et al. 2009 used DE for SLAM)."""

    F: float = Field(default=0.5, gt=0, le=2)
    """Differential weight."""
    CR: float = Field(default=0.9, ge=0, le=1)
    """Crossover rate."""


class ESConfig(_Model):
    """Separable CMA-ES (Ros & Hansen 2008) over the genes in units of their bounds."""

    offspring: int = Field(default=20, ge=4, le=100_000)
    """λ: paths sampled around the mean per iteration; the best half is recombined."""
    step: float = Field(default=0.3, gt=0)
    """Initial step size σ, as a fraction of each gene's bound."""


class LineConfig(_Model):
    """Split-and-merge thresholds (metres, radians)."""

    split: float = Field(default=0.05, gt=0)
    gap: float = Field(default=0.2, gt=0)
    gap_ratio: float = Field(default=0.05, ge=0)
    merge_angle: float = Field(default=0.05, gt=0)
    merge_offset: float = Field(default=0.06, gt=0)
    min_points: int = Field(default=6, ge=2, le=100_000)
    min_length: float = Field(default=0.3, ge=0)
    max_range: float | None = Field(default=None, gt=0, le=1000)
    """Ignore returns beyond this [m] (they are sparse and noisy)."""


class LBGAOMConfig(_Model):
    """The line-based GA (thesis chapter 6): line fitness and its mutation."""

    mutation: Literal["gaussian", "hom"] = "gaussian"
    sigma: float = Field(default=0.25, gt=0)
    """Gaussian mutation step as a fraction of each gene's bound."""
    angle_res: float = Field(default=0.0523599, gt=0, le=0.5236)
    """Orientation bin of the line clusters [rad] (default 3°, at most 30°)."""
    offset_res: float = Field(default=0.08, gt=0)
    """Offset bin of the line clusters [m]."""
    penalty: float = Field(default=0.5, ge=0)
    """Weight of the line-cluster count (clusters per segment)."""
    merge_scans: int = Field(default=12, ge=1, le=100_000)
    """Consecutive scans whose collinear segments become one primitive, placed by the
    block's middle scan (1: every scan's segments on their own)."""
    lines: LineConfig = LineConfig()
    """Split-and-merge thresholds of the line extraction."""


class OnlineConfig(_Model):
    """The online pipeline: motion filter, submaps, front-end, loops, back-end."""

    min_travel: float = Field(default=0.2, gt=0)
    """Motion filter: process a scan after this much travel [m] ..."""
    min_turn: float = Field(default=0.1, gt=0)
    """... or this much turning [rad] ..."""
    max_interval: float = Field(default=10.0, gt=0)
    """... or this much time [s] since the last processed scan."""
    scan_min_range: float = Field(default=0.1, ge=0)
    """Readings below this are invalid [m]."""
    scan_max_range: float = Field(default=30.0, gt=0, le=1000)
    """Returns beyond this are not used for matching and mapping [m]."""
    max_points: int = Field(default=180, ge=8, le=100_000)
    """Matching uses at most this many endpoints per scan (evenly thinned)."""
    field_resolution: float = Field(default=0.05, gt=0)
    """Cell size of the submaps' likelihood fields [m]."""
    field_sigma: float = Field(default=0.1, gt=0, le=2)
    """Likelihood field exp(−d²/2σ²) of the front-end [m]."""
    submap_scans: int = Field(default=20, ge=2, le=100_000)
    """A new submap starts every this many processed scans; each holds twice as many."""
    field_refresh: int = Field(default=5, ge=1, le=100_000)
    """Rebuild an active submap's field from its occupied cells every this many scans."""
    submap_size: float = Field(default=80.0, gt=0, le=1000)
    """Side of an active submap's grid [m] (cropped when the submap is finished)."""
    front_population: int = Field(default=32, ge=2, le=100_000)
    front_generations: int = Field(default=8, ge=1, le=10_000)
    odom_noise: tuple[float, float, float, float] = (0.02, 0.1, 0.02, 0.1)
    """Odometry error model of one step: σ_xy = a + b·travel [m], σ_θ = c + d·|turn| [rad]."""
    front_window: float = Field(default=3.0, gt=0)
    """Front-end search window around the odometry prediction, in σ of the error model."""
    motion_prior: float = Field(default=0.01, ge=0)
    """Weight of the odometry motion prior (×|Δ|²/2σ² of the error model) against the scan's
    mean d²/2σ_field² (0: no prior; the search then slides along corridors)."""
    refine_iterations: int = Field(default=10, ge=0, le=10_000)
    """Gauss–Newton iterations of the local refinement (0: none)."""
    front_observed: bool = True
    """Refine the front-end match once more on the points that fall where the submap has
    seen anything (points beyond its known area otherwise pull every step short)."""
    bridge_gap: float = Field(default=3.0, ge=0)
    """Submaps join neighbouring returns up to this far apart [m] when the returns on both
    sides continue their line (a wall seen at a grazing angle, not a row of dots)."""
    bridge_tol: float = Field(default=0.05, gt=0)
    """... within this distance of the line [m]."""
    match_kappa: float = Field(default=10.0, gt=0)
    """A match's covariance: κ·σ̂²·(Σ w·JJᵀ)⁻¹ (κ: returns on one wall do not err
    independently)."""
    match_sigma: float = Field(default=0.02, gt=0)
    """Smallest residual standard deviation σ̂ a match's covariance assumes [m]."""
    match_floor_xy: float = Field(default=0.01, ge=0)
    """Smallest standard deviation a match can claim [m] ..."""
    match_floor_theta: float = Field(default=0.005, ge=0)
    """... and [rad]."""
    match_probe_xy: float = Field(default=0.3, ge=0)
    """Information verified at the scale of the search: the scan is moved this far [m] ...
    """
    match_probe_theta: float = Field(default=0.1, ge=0)
    """... and turned this far [rad] both ways; where its mean likelihood falls by a share f,
    the match holds at most the information of (f − match_min_drop) / (1 − match_min_drop)
    of its returns with full slopes along that direction (the end of what a submap saw of a
    corridor's wall has a slope but no information). 0: the Hessian alone."""
    match_min_drop: float = Field(default=0.1, ge=0, lt=1)
    """A profile that falls by less than this share holds no information."""
    edge_covariance: Literal["match", "constant"] = "match"
    """Front-end edges: the match's covariance fused with odometry's, or the constant
    odom_sigma_xy / odom_sigma_theta."""
    front_check: bool = True
    """Judge every front-end match against odometry (see front_gate)."""
    front_gate: float = Field(default=16.27, gt=0)
    """A match whose squared Mahalanobis distance from the odometry prediction exceeds this
    (χ², 3 dof, 0.999) is doubtful: a wider search without the prior decides."""
    front_retry_window: float = Field(default=3.0, gt=1)
    """That search's window, in multiples of front_window."""
    front_min_margin: float = Field(default=0.05, ge=0)
    """It overrules odometry (in the directions the scan constrains) only if its score beats
    its runner-up's by this much ..."""
    front_min_score: float = Field(default=0.3, ge=0, le=1)
    """... and its mean likelihood is at least this; else the odometry prediction is kept."""
    match_distinct: float = Field(default=11.34, gt=0)
    """A candidate is another explanation of a scan (a runner-up) when its squared
    Mahalanobis distance from the match under the match's covariance exceeds this (χ², 3
    dof, 0.99)."""
    loops: bool = True
    loop_every: int = Field(default=3, ge=1, le=100_000)
    """Search loop closures at every k-th processed scan."""
    loop_radius: float = Field(default=6.0, gt=0)
    """Candidate submaps: centre within this distance of the current estimate [m]."""
    loop_candidates: int = Field(default=3, ge=1, le=1_000)
    """At most this many (nearest) candidate submaps per search."""
    loop_window_xy: float = Field(default=2.0, gt=0)
    loop_window_theta: float = Field(default=0.4, gt=0)
    loop_population: int = Field(default=96, ge=2, le=100_000)
    loop_generations: int = Field(default=16, ge=1, le=10_000)
    loop_retry: int = Field(default=10, ge=1, le=100_000)
    """After a failed wide search against a submap, only the cheap test (Gauss–Newton from
    the graph's guess) for this many processed scans."""
    loop_points: int = Field(default=120, ge=8, le=100_000)
    """The wide loop search scores at most this many of the query's points."""
    loop_sigma: float = Field(default=0.3, gt=0)
    """Coarse likelihood field of the wide loop search [m]."""
    loop_min_score: float = Field(default=0.55, ge=0, le=1)
    """Accept a closure only if its mean likelihood is at least this ..."""
    loop_max_free: float = Field(default=0.05, ge=0, le=1)
    """... and at most this share of its endpoints falls in the submap's free space."""
    loop_history: int = Field(default=3, ge=1, le=1_000)
    """Loop query: the current scan and this many previous processed scans (a local map)."""
    odom_sigma_xy: float = Field(default=0.02, gt=0)
    """Front-end edges' noise [m] ..."""
    odom_sigma_theta: float = Field(default=0.01, gt=0)
    """... and [rad]."""
    loop_sigma_xy: float = Field(default=0.05, gt=0)
    loop_sigma_theta: float = Field(default=0.02, gt=0)
    loop_covariance: Literal["match", "constant"] = "match"
    """Loop edges: the match's covariance, or the constant loop_sigma_xy / _theta."""
    loop_check: bool = True
    """Verify every matched closure against the graph before adding it (loop_gate)."""
    loop_gate: float = Field(default=16.27, gt=0)
    """A closure whose squared Mahalanobis distance from the graph's estimate (under both
    covariances, the graph's from iSAM2's marginals) exceeds this (χ², 3 dof, 0.999) is
    inconsistent and left out."""
    robust: Literal["huber", "cauchy"] = "huber"
    robust_k: float = Field(default=1.0, gt=0)
    """Robust kernel width, in units of the loop edge's sigma."""
    final_rounds: int = Field(default=2, ge=0, le=100)
    """After the batch optimisation: rounds of re-matching every processed scan against one
    global map built from the optimised poses (0: none)."""
    final_sigma: float = Field(default=0.03, gt=0)
    """Huber knee [m] of that re-match (its field is an exact distance transform)."""
    final_all: bool = True
    """Also match the scans the motion filter skipped against the final global map
    (Gauss–Newton from their odometry-interpolated pose), so every pose comes from the laser."""
    final_centroids: bool = True
    """The final map's distances are to the mean of the returns in the nearest occupied cell
    (walls between cell centres) instead of to the cell's centre."""
    final_check: bool = True
    """In the final re-matches a scan's motion is fused with its pose from the graph by their
    covariances (the match's as front-end matches'): along a corridor's axis it keeps the
    graph's pose instead of sliding to wherever its few features fit."""
    final_guess_sigma_xy: float = Field(default=0.1, gt=0)
    """The graph pose's standard deviation in that fusion [m] ..."""
    final_guess_sigma_theta: float = Field(default=0.05, gt=0)
    """... and [rad]."""
    final_prior: float = Field(default=0.01, ge=0)
    """Weight of the pull towards the optimised pose in that re-match (×|Δ|²/2σ² of the
    front-end edges' noise)."""
    smooth: bool = True
    """Last: smooth every scan's pose with point-to-line ICP against its neighbours in time
    (one pose graph: ICP edges and a prior at each map-matched pose)."""
    smooth_sigma_xy: float = Field(default=0.03, gt=0)
    """That prior's standard deviation [m] ..."""
    smooth_sigma_theta: float = Field(default=0.01, gt=0)
    """... and [rad]."""
    max_jump: float = Field(default=2.0, gt=0)
    """An odometry step between two scans longer than this [m] is a jump."""


UNJUDGED: dict[str, Any] = {
    "front_observed": False, "bridge_gap": 0.0, "edge_covariance": "constant",
    "loop_covariance": "constant", "loop_check": False, "front_check": False,
    "final_check": False, "smooth": False, "match_probe_xy": 0.0, "match_probe_theta": 0.0,
}
"""``[online]`` settings that turn off every judgement of a match (covariances, checks,
gates) and the fixes of the corridor failures: the online pipeline without them (with
today's loop search and random streams), for comparisons (``benchmarks/stress.py``, the
tests)."""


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
        if isinstance(data, dict) and data.get("method") is None:
            data = {**data, "method": "odometry" if data.get("pipeline") == "path" else "hom"}
        return data

    @model_validator(mode="after")
    def _check_method(self) -> RunConfig:
        if self.pipeline == "online" and self.method in ("pf", "de", "es"):
            raise ValueError(f"method {self.method!r} works on the path pipeline only; the "
                             "online pipeline takes hom, ga, lbgaom, rmhc or odometry")
        if self.faults.false_loops and (self.pipeline != "online" or self.method == "odometry"
                                        or not self.online.loops):
            raise ValueError("faults.false_loops needs loop closure: the online pipeline with "
                             "a matching method (not odometry) and online.loops = true")
        if self.hom.search == "mean" and (self.pipeline != "path" or self.method != "hom"):
            raise ValueError("hom.search = 'mean' applies to --method hom on the path pipeline "
                             "only; elsewhere HOM's mutation runs inside the GA (search 'ga')")
        if self.pipeline == "path" and self.method == "lbgaom":
            self._lbgaom_budget()
        return self

    def _lbgaom_budget(self) -> None:
        """LBGAOM's evaluations are ~15x cheaper than Layer 2's, so unless the GA's population
        or budget was set, it gets population 80 and 30 000 evaluations (about a second on
        the chapter 6 paths; with the GA's 40 × 80 some runs stall, docs/decisions.md). The
        values are written into the settings, so a saved config.toml reproduces the run."""
        given = self.ga.model_fields_set
        update: dict[str, Any] = {}
        if "population" not in given:
            update["population"] = LBGAOM_POPULATION
        if not given & {"generations", "max_evaluations"}:
            update.update(generations=100_000, max_evaluations=LBGAOM_EVALUATIONS)
        if update:
            object.__setattr__(self, "ga", self.ga.model_copy(update=update))


def deep_update(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = deep_update(out[k], v) if isinstance(v, dict) and isinstance(out.get(k),
                                                                              dict) else v
    return out


def read_toml(path: str | Path) -> dict[str, Any]:
    """A TOML file as a dict; a missing or malformed file is a ConfigError naming it."""
    p = Path(path)
    try:
        text = read_text(p, "TOML file")
    except InputError as exc:
        raise ConfigError(str(exc)) from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML ({exc})") from None


def describe(exc: ValidationError) -> str:
    """A pydantic error as ``key: message; ...`` with dotted keys."""
    return "; ".join(f"{'.'.join(str(x) for x in e['loc']) or 'settings'}: "
                     f"{e['msg'].removeprefix('Value error, ')}" for e in exc.errors())


def load_config(model: type[_Model], path: str | Path | None = None,
                overrides: dict[str, Any] | None = None) -> Any:
    """Build ``model`` from defaults, a TOML file and a dict of overrides (None values dropped)."""
    data = read_toml(path) if path is not None else {}
    data = deep_update(data, _drop_none(overrides or {}))
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        where = f"{path}: " if path else ""
        raise ConfigError(f"{where}invalid setting: {describe(exc)}") from None


def _drop_none(d: dict[str, Any]) -> dict[str, Any]:
    return {k: _drop_none(v) if isinstance(v, dict) else v for k, v in d.items()
            if v is not None}


def to_toml_dict(cfg: BaseModel) -> dict[str, Any]:
    """The settings as a TOML-writable dict (TOML has no null: unset values are left out)."""
    return cfg.model_dump(mode="json", exclude_none=True)
