"""The online pipeline's settings: one section per step (``[online.motion]``,
``[online.front]``, ...) and the pose search's."""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import Field, field_validator

from evoslam.config.base import _Model
from evoslam.io.files import is_number


class PoseSearchConfig(_Model):
    """The evolutionary search over one pose (front-end and loop closure matches): the
    evolutionary core's operators (:mod:`evoslam.evolve.core`) with a pose's settings. The
    genes are the offset from the prediction, bounded by the search window; the GA keeps the
    best, selects by 2-tournament and recombines uniformly."""

    anneal: float = Field(default=0.8, ge=0, lt=1)
    """Every method's mutation spread shrinks linearly over the generations, to 1 − anneal
    of itself at the last one."""
    epsilon: float = Field(default=0.5, ge=0)
    """hom, lbgaom: HOM's particles around a child of rank r spread by (epsilon · (1 − r) +
    sigma_min) × the window (as ``hom.epsilon`` and ``hom.sigma_min`` do for a path gene's
    bound): epsilon is the extra spread of the worst-ranked child ..."""
    sigma_min: float = Field(default=0.05, ge=0)
    """... and sigma_min the best-ranked one's."""
    n_mutation: int = Field(default=2, ge=1, le=1_000)
    """hom, lbgaom: particles per child, one of which replaces it (``hom.n_mutation``)."""
    tau: float = Field(default=0.5, gt=0)
    """hom, lbgaom: resampling temperature, in units of the particles' score std."""
    sigma_ga: float = Field(default=0.2, gt=0)
    """ga: Gaussian mutation of every gene, its std as a fraction of the window."""
    sigma_rmhc: float = Field(default=0.3, gt=0)
    """rmhc: the same for the hill climber's mutants (population − 1 per step)."""


class MotionConfig(_Model):
    """The motion filter (which scans are processed) and the odometry's error model."""

    min_travel: float = Field(default=0.2, gt=0)
    """Motion filter: process a scan after this much travel [m] ..."""
    min_turn: float = Field(default=0.1, gt=0)
    """... or this much turning [rad] ..."""
    max_interval: float = Field(default=10.0, gt=0)
    """... or this much time [s] since the last processed scan."""
    odom_noise: tuple[float, float, float, float] = (0.02, 0.1, 0.02, 0.1)
    """Odometry error model of one step: σ_xy = a + b·travel [m], σ_θ = c + d·|turn| [rad]."""
    calibrate: bool = True
    """Estimate odometry's systematic errors (heading drift per metre, turn and travel
    scale) from the matches that constrain them, and take them out of each step before the
    front-end predicts from it (:mod:`evoslam.online.calibrate`)."""
    calibrate_length: float = Field(default=30.0, gt=0)
    """That estimate forgets its evidence over this much travel [m] (turning counts half a
    metre per radian)."""
    max_jump: float = Field(default=2.0, gt=0)
    """An odometry step between two scans longer than this [m] ..."""
    max_speed: float = Field(default=3.0, gt=0)
    """... and faster than this [m/s] over the time between them is a jump (a reset or a
    glitch, replaced by no motion); a long step over a long time is travel (logs that keep
    one scan per metre or more)."""


class ScanConfig(_Model):
    """Which readings of a scan are used."""

    min_range: float = Field(default=0.1, ge=0)
    """Readings below this are invalid [m]."""
    max_range: float = Field(default=30.0, gt=0, le=1000)
    """Returns beyond this are not used for matching and mapping [m]."""
    max_points: int = Field(default=180, ge=8, le=100_000)
    """Matching uses at most this many endpoints per scan (evenly thinned)."""


class SubmapConfig(_Model):
    """The submaps the front-end matches against: occupancy counts and a likelihood field."""

    scans: int = Field(default=20, ge=2, le=100_000)
    """A new submap starts every this many processed scans; each holds twice as many."""
    size: float = Field(default=80.0, gt=0, le=1000)
    """Side of an active submap's grid [m] at its start; it grows to hold what its scans
    see, and is cropped when the submap is finished."""
    resolution: float = Field(default=0.05, gt=0)
    """Cell size of the submaps' likelihood fields [m]."""
    field_sigma: float = Field(default=0.1, gt=0, le=2)
    """Likelihood field exp(−d²/2σ²) of the front-end [m]."""
    refresh: int = Field(default=5, ge=1, le=100_000)
    """Rebuild an active submap's field from its occupied cells every this many scans."""
    bridge_gap: float = Field(default=3.0, ge=0)
    """Submaps join neighbouring returns up to this far apart [m] when the returns on both
    sides continue their line (a wall seen at a grazing angle, not a row of dots)."""
    bridge_tol: float = Field(default=0.05, gt=0)
    """... within this distance of the line [m]."""


class FrontConfig(_Model):
    """The front-end: each processed scan matched against the active submap."""

    population: int = Field(default=32, ge=2, le=100_000)
    """The pose search's population ..."""
    generations: int = Field(default=8, ge=1, le=10_000)
    """... and generations (its operators: ``online.search``)."""
    window: float = Field(default=3.0, gt=0)
    """Front-end search window around the odometry prediction, in σ of the error model."""
    motion_prior: float = Field(default=0.01, ge=0)
    """Weight of the odometry motion prior (×|Δ|²/2σ² of the error model) against the scan's
    mean d²/2σ_field² (0: no prior; the search then slides along corridors)."""
    submap: Literal["oldest", "best"] = "oldest"
    """Match against the oldest active submap, or the active submap that explains the scan
    best at its prediction."""
    observed: bool = True
    """Refine the front-end match once more on the points that fall where the submap has
    seen anything (points beyond its known area otherwise pull every step short)."""
    covariance: Literal["match", "constant"] = "match"
    """Front-end edges: the match's covariance fused with odometry's, or the constant
    backend.odom_sigma_xy / odom_sigma_theta."""
    check: bool = True
    """Judge every front-end match against odometry (see gate)."""
    gate: float = Field(default=16.27, gt=0)
    """A match whose squared Mahalanobis distance from the odometry prediction exceeds this
    (χ², 3 dof, 0.999) is doubtful: a wider search without the prior decides."""
    doubt: float = Field(default=4.0, ge=0)
    """A match within the gate but farther than this (the same squared distance) from the
    prediction enters the graph with the difference added to its covariance, in the share
    of the scan its submap did not see (0: never; only with ``check`` and the match's
    ``covariance``; at ``gate`` or above: never, such a match is judged instead)."""
    referee: float = Field(default=0.0, ge=0, le=1)
    """A match that agreed with odometry, on a scan less than this share of which fell where
    its submap saw anything (0: none), is checked against the step measured
    from the previous processed scan alone (point-to-line ICP); when the two lie farther
    apart than ``doubt``, the one nearer the prediction is kept (only with ``check`` and a
    ``doubt`` above 0)."""
    retry_window: float = Field(default=3.0, gt=1)
    """That search's window, in multiples of window."""
    min_margin: float = Field(default=0.05, ge=0)
    """It overrules odometry (in the directions the scan constrains) only if its score beats
    its runner-up's by this much ..."""
    min_score: float = Field(default=0.3, ge=0, le=1)
    """... and its mean likelihood is at least this; else the odometry prediction is kept."""


class MatchConfig(_Model):
    """What a match claims: its local refinement, its covariance and how much of it is
    verified (front-end, loop closures and final passes alike)."""

    refine_iterations: int = Field(default=10, ge=0, le=10_000)
    """Gauss–Newton iterations of the local refinement (0: none)."""
    kappa: float = Field(default=10.0, gt=0)
    """A match's covariance: κ·σ̂²·(Σ w·JJᵀ)⁻¹ (κ: returns on one wall do not err
    independently)."""
    sigma: float = Field(default=0.02, gt=0)
    """Smallest residual standard deviation σ̂ a match's covariance assumes [m]."""
    floor_xy: float = Field(default=0.01, ge=0)
    """Smallest standard deviation a match can claim [m] ..."""
    floor_theta: float = Field(default=0.005, ge=0)
    """... and [rad]."""
    probe_xy: float = Field(default=0.3, ge=0)
    """Information verified at the scale of the search: the scan is moved this far [m] ...
    """
    probe_theta: float = Field(default=0.1, ge=0)
    """... and turned this far [rad] both ways; where its mean likelihood falls by a share f,
    the match holds at most the information of (f − min_drop) / (1 − min_drop)
    of its returns with full slopes along that direction (the end of what a submap saw of a
    corridor's wall has a slope but no information). 0: the Hessian alone."""
    min_drop: float = Field(default=0.1, ge=0, lt=1)
    """A profile that falls by less than this share holds no information."""
    distinct: float = Field(default=11.34, gt=0)
    """A candidate is another explanation of a scan (a runner-up) when its squared
    Mahalanobis distance from the match under the match's covariance exceeds this (χ², 3
    dof, 0.99)."""


class LoopConfig(_Model):
    """Loop closures: the wide search against finished submaps, their verification and
    their edges."""

    enabled: bool = True
    """Search loop closures at all."""
    every: int = Field(default=3, ge=1, le=100_000)
    """Search loop closures at every k-th processed scan."""
    radius: float = Field(default=6.0, gt=0)
    """Candidate submaps: centre within this distance of the current estimate [m]."""
    candidates: int = Field(default=3, ge=1, le=1_000)
    """At most this many (nearest) candidate submaps per search."""
    tied: bool = True
    """Skip a candidate that a closure already tied to a nearer candidate the same search
    searches: a place mapped on several passes has a submap of each, and once they are tied
    to each other a closure to the nearest ties the robot to them all (off: every
    candidate is searched)."""
    window_xy: float = Field(default=2.0, gt=0)
    """The wide search's window around the graph's estimate [m] ..."""
    window_theta: float = Field(default=0.4, gt=0)
    """... and [rad], at least."""
    drift: float = Field(default=0.01, ge=0)
    """The front-end's drift, one σ of position per metre travelled: towards a submap
    that is D metres away through the map's links (the least travel since the robot was
    last tied to it), the candidates' radius and the wide window grow to 3·drift·D ..."""
    drift_theta: float = Field(default=0.0005, ge=0)
    """... and the heading window to 3·drift_theta·D [rad per metre] ..."""
    max_window_xy: float = Field(default=10.0, gt=0)
    """... up to this [m] ..."""
    max_window_theta: float = Field(default=1.0, gt=0, le=3.1416)
    """... and this [rad]."""
    tie_beyond: float = Field(default=10.0, ge=0)
    """A closure ties the query to the submap's anchor (the submap held rigid), unless the
    submap's scan nearest where it matched lies more than this much travel from the anchor
    [m]: then to that scan (0: always the nearest scan)."""
    alias_margin: float = Field(default=0.05, ge=0)
    """A closure that fits within this score of its own elsewhere along its weakest
    direction (doors along a corridor) says nothing along it: its covariance along that
    direction is "no information" (0: not tested; tested only for closures with the match's
    covariance, ``covariance = "match"``) ..."""
    alias_reject: float = Field(default=0.02, ge=0)
    """... and one that fits there within this of its own, or better, is rejected ..."""
    alias_step: float = Field(default=0.5, gt=0)
    """... tested by shifts of this [m] up to the window."""
    population: int = Field(default=96, ge=2, le=100_000)
    """Its population ..."""
    generations: int = Field(default=16, ge=1, le=10_000)
    """... and generations."""
    retry: int = Field(default=10, ge=1, le=100_000)
    """After a failed wide search against a submap, only the cheap test (Gauss–Newton from
    the graph's guess) for this many processed scans."""
    points: int = Field(default=120, ge=8, le=100_000)
    """The wide loop search scores at most this many of the query's points."""
    field_sigma: float = Field(default=0.3, gt=0)
    """Coarse likelihood field of the wide loop search [m]."""
    min_score: float = Field(default=0.55, ge=0, le=1)
    """Accept a closure only if its mean likelihood is at least this ..."""
    max_free: float = Field(default=0.05, ge=0, le=1)
    """... and at most this share of its endpoints falls in the submap's free space."""
    history: int = Field(default=3, ge=1, le=1_000)
    """Loop query: the current scan and this many previous processed scans (a local map)."""
    sigma_xy: float = Field(default=0.05, gt=0)
    """Loop edges' constant noise [m] ..."""
    sigma_theta: float = Field(default=0.02, gt=0)
    """... and [rad]."""
    covariance: Literal["match", "constant"] = "match"
    """Loop edges: the match's covariance, or the constant sigma_xy / sigma_theta."""
    check: bool = True
    """Verify every matched closure against the graph before adding it (gate)."""
    gate: float = Field(default=16.27, gt=0)
    """A closure whose squared Mahalanobis distance from the graph's estimate (under both
    covariances, the graph's from iSAM2's marginals) exceeds this (χ², 3 dof, 0.999) is
    inconsistent and left out."""


class BackendConfig(_Model):
    """The pose graph (iSAM2): the front-end edges' constant noise and the loop edges'
    robust kernel."""

    odom_sigma_xy: float = Field(default=0.02, gt=0)
    """Front-end edges' noise [m] ..."""
    odom_sigma_theta: float = Field(default=0.01, gt=0)
    """... and [rad]."""
    scan_icp: Annotated[float, Field(ge=0)] | Literal["auto"] = "auto"
    """Each node also measured against the one before by point-to-line ICP of their scans,
    an edge beside the front-end's for the step's translation, its covariance this κ times
    ICP's own; 0: no such edges. "auto" (the default): κ 5 for a laser whose beams change
    from scan to scan (interlaced: the front-end alone maps its steps long), none for
    another (on the building battery's sparse scans the edges cost more than they gain;
    docs/decisions.md). Never with the odometry method."""
    robust: Literal["huber", "cauchy"] = "huber"
    robust_k: float = Field(default=1.0, gt=0)
    """Robust kernel width, in units of the loop edge's sigma."""

    @field_validator("scan_icp", mode="before")
    @classmethod
    def _kappa_or_auto(cls, v: Any) -> Any:
        """One message for what is neither (pydantic's would name both union branches)."""
        if v == "auto":
            return v
        if isinstance(v, str) and is_number(v.strip()):  # e.g. from --set
            v = float(v)
        if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) and v >= 0:
            return v
        raise ValueError(f'{v!r} is neither a number ≥ 0 nor "auto"')


class FinalConfig(_Model):
    """After the batch optimisation: the scans re-matched against one global map."""

    rounds: int = Field(default=2, ge=0, le=100)
    """Rounds of re-matching every processed scan against one global map built from the
    optimised poses (0: none)."""
    sigma: float = Field(default=0.03, gt=0)
    """Huber knee [m] of that re-match (its field is an exact distance transform)."""
    skipped: bool = True
    """Also match the scans the motion filter skipped against the final global map
    (Gauss–Newton from their odometry-interpolated pose), so every pose comes from the laser."""
    centroids: bool = True
    """The final map's distances are to the mean of the returns in the nearest occupied cell
    (walls between cell centres) instead of to the cell's centre."""
    check: bool = True
    """In the final re-matches a scan's motion is fused with its pose from the graph by their
    covariances (the match's as front-end matches'): along a corridor's axis it keeps the
    graph's pose instead of sliding to wherever its few features fit."""
    guess_sigma_xy: float = Field(default=0.1, gt=0)
    """The graph pose's standard deviation in that fusion [m] ..."""
    guess_sigma_theta: float = Field(default=0.05, gt=0)
    """... and [rad]."""
    prior: float = Field(default=0.01, ge=0)
    """Weight of the pull towards the optimised pose in that re-match (×|Δ|²/2σ² of the
    front-end edges' noise)."""


class SmoothConfig(_Model):
    """Last: every scan's pose smoothed with point-to-line ICP against its neighbours in
    time."""

    enabled: bool = True
    """One pose graph: ICP edges and a prior at each map-matched pose."""
    sigma_xy: float = Field(default=0.03, gt=0)
    """That prior's standard deviation [m] ..."""
    sigma_theta: float = Field(default=0.01, gt=0)
    """... and [rad]."""


class HealthConfig(_Model):
    """The run's own verdict on its map, without any truth (:mod:`evoslam.online.health`)."""

    enabled: bool = True
    """Check the final map against itself and report a verdict."""
    region: int = Field(default=20, ge=2, le=100_000)
    """Regions of this many consecutive processed scans are checked against each other."""
    coverage: float = Field(default=0.3, gt=0, le=1)
    """Two regions overlap when at least this share of one's returns fall where the other
    looked ..."""
    contradiction: float = Field(default=0.25, gt=0, le=1)
    """... and contradict each other when more than this share of those returns lie in
    the other's free space."""
    contradicted_share: float = Field(default=0.35, gt=0, le=1)
    """The map is broken when more than this share of its pairs that overlap each other
    contradict each other both ways ..."""
    min_pairs: int = Field(default=5, ge=1, le=100_000)
    """... of at least this many pairs."""
    relocalise: float = Field(default=0.5, gt=0, le=1)
    """A region contradicting another by more than this is re-localised against it ..."""
    poor_fit: float = Field(default=0.25, ge=0, le=1)
    """... when its mean likelihood where the map has it is below this ..."""
    better_fit: float = Field(default=0.25, ge=0, le=1)
    """... and misplaced when it fits at least this much better (and passes the loop
    closures' score and free-space tests) ..."""
    offset_xy: float = Field(default=0.3, gt=0)
    """... at least this far away [m] ..."""
    offset_theta: float = Field(default=0.05, gt=0)
    """... or turned this much [rad]; two such corrections from two other regions agree
    within these."""
    window_xy: float = Field(default=2.0, gt=0)
    """The re-localisation's window [m] ..."""
    window_theta: float = Field(default=0.6, gt=0, le=3.1416)
    """... and [rad]."""
    repair: bool = True
    """The last misplaced stretch, when no region after it is verified in place, is moved
    to the log's end as one rigid piece where its correction says, and kept if the map
    checked again has fewer misplaced regions, as many checked, and no larger share of
    contradicting pairs (misplaced regions before it are only reported)."""


class OnlineConfig(_Model):
    """The online pipeline, a section per step: motion filter and scans, submaps, front-end,
    matches, loop closures, back-end, final passes, smoothing; and the pose search all
    matches share."""

    motion: MotionConfig = MotionConfig()
    scan: ScanConfig = ScanConfig()
    submap: SubmapConfig = SubmapConfig()
    front: FrontConfig = FrontConfig()
    match: MatchConfig = MatchConfig()
    loop: LoopConfig = LoopConfig()
    backend: BackendConfig = BackendConfig()
    final: FinalConfig = FinalConfig()
    smooth: SmoothConfig = SmoothConfig()
    health: HealthConfig = HealthConfig()
    search: PoseSearchConfig = PoseSearchConfig()
    """The pose search's operators (its population and generations: front and loop)."""


UNJUDGED: dict[str, Any] = {
    "front": {"observed": False, "covariance": "constant", "check": False},
    "submap": {"bridge_gap": 0.0},
    "loop": {"covariance": "constant", "check": False},
    "final": {"check": False},
    "smooth": {"enabled": False},
    "match": {"probe_xy": 0.0, "probe_theta": 0.0},
}
"""``[online]`` settings that turn off every judgement of a match (covariances, checks,
gates) and the fixes of the corridor failures: the online pipeline without them (with
today's loop search and random streams), for comparisons (``benchmarks/stress.py``, the
tests)."""
