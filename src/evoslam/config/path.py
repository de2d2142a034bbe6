"""The settings of reading a log, drawing its map, and the path pipeline: fitness,
chromosome, budget, and each path optimiser's own section."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from evoslam.config.base import _Model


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
    """No-return readings mark free space up to this range only [m] (the map and the online
    submaps alike)."""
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


class ChromosomeConfig(_Model):
    """A path as genes (every path optimiser's): the odometry cut into segments, each with a
    distance and a heading gene within its bounds."""

    segment_length: float = Field(default=2.0, gt=0)
    """Odometry trace is cut into segments of this travelled distance [m]."""
    bound_distance: float = Field(default=0.04, gt=0, lt=1)
    """Bound of the distance gene: a fraction of the segment's travelled distance."""
    bound_heading: float = Field(default=0.0174533, gt=0)
    """Bound of the heading gene per segment [rad] (default 1°)."""
    bound_heading_turn: float = Field(default=0.03, ge=0)
    """Extra heading bound per radian the segment turns (rotation noise grows with turning)."""


class BudgetConfig(_Model):
    """The evaluation budget every path optimiser shares."""

    max_evaluations: int | None = Field(default=None, ge=1, le=10**10)
    """Stop once this many paths were scored: the equal budget of every path optimiser (GA,
    HOM, LBGAOM, RMHC, PF, DE, ES). None: the GA's nominal population + generations × (population −
    elitism)."""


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
    track_truth: bool = False
    """With a known true path: record the best path's ATE and the wall time at every
    generation (GA, HOM, LBGAOM), to measure the time to reach an accuracy."""
    mutation_step: float = Field(default=0.25, gt=0)
    """Fixed mutation value δ as a fraction of the gene's bound."""
    init_spread: float = Field(default=0.5, ge=0, le=1)
    """Initial genes uniform in ±init_spread × bound (individual 0 is raw odometry)."""

    @model_validator(mode="after")
    def _check(self) -> GAConfig:
        if self.q > self.population:
            raise ValueError(f"q = {self.q} is larger than the population ({self.population})")
        if self.elitism >= self.population:
            raise ValueError(
                f"elitism = {self.elitism} must be below the population ({self.population})"
            )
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
    directed: bool = True
    """Lines have a side, the one their wall was seen from (orientations over 360°): the two
    faces of a thin wall stay two lines instead of scoring for being moved onto one. False:
    lines without a side, as first implemented (docs/results/ch6/: on the whole thesis
    route, median ATE 0.184 m undirected, 0.116 m directed)."""
    lines: LineConfig = LineConfig()
    """Split-and-merge thresholds of the line extraction."""
