"""Simulator settings: :class:`SimConfig`, with per-world defaults.

Every field has a default; a TOML table or a world's ``sim.*`` header lines
override any subset. Precedence (highest first): fields the caller set
explicitly on the :class:`SimConfig` it passes, then the world's
``sim_defaults``, then the defaults below. :func:`resolve` applies it.

Units are SI: metres, radians, seconds. Noise parameters follow the odometry
motion model of Thrun, Burgard and Fox, *Probabilistic Robotics*, table 5.6
(see :mod:`evoslam.sim.robot` for the exact formula):

==========  ==================  ====================================================
alpha1      rad²/rad²  (0.005)  rotation noise from rotation: std 7 % of a step's turn
alpha2      rad²/m²   (0.0005)  rotation noise from translation: std 0.022 rad per m
alpha3      m²/m²       (0.01)  translation noise from translation: std 10 % of a step
alpha4      m²/rad²   (0.0005)  translation noise from rotation: std 0.022 m per rad
==========  ==================  ====================================================

The noise is drawn independently per motion step (``dt``), so its spread
over a path of length L in steps of length l grows like sqrt(L·l): at the
defaults (l = 5 cm) about 0.2 m over 100 m. The systematic biases
(``scale_bias``, ``heading_bias``) do not average out and dominate the drift
(1.5 m and 15° over 100 m), as in real wheel odometry.

``interlace`` = k > 1 shifts the beams of scan j by (j mod k)·step/k, step =
fov/(n_beams − 1), and drops the beams beyond +fov/2: the default 181 beams
over 180° with k = 4 cycle through start angles −90°, −89.75°, −89.5°,
−89.25° with 181, 180, 180, 180 readings, like a SICK laser in interlaced
mode. The log then has per-scan beam geometry (see :mod:`evoslam.log`).
"""

from __future__ import annotations

import math
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, model_validator


class SimConfig(BaseModel):
    """Settings of the robot, its odometry and its laser."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    # robot motion (robotmove)
    dt: float = Field(0.1, gt=0, description="time step of motion and odometry [s]")
    speed: float = Field(0.5, gt=0, description="maximum forward speed [m/s]")
    turn_rate: float = Field(1.0, gt=0, description="maximum turn rate [rad/s]")
    heading_gain: float = Field(2.0, gt=0, description="steering gain on heading error [1/s]")
    turn_in_place: float = Field(
        0.35, gt=0, description="turn in place above this heading error [rad]"
    )
    approach_distance: float = Field(
        0.6,
        ge=0,
        description="slow down within this distance of "
        "a waypoint where the robot must stop or turn sharply [m]",
    )
    min_speed: float = Field(0.1, gt=0, description="slowest approach speed [m/s]")
    reach_tolerance: float = Field(
        0.03, gt=0, description="a waypoint is reached within this distance [m]"
    )
    robot_radius: float = Field(0.2, ge=0, description="the path must keep this clearance [m]")
    # odometry (Probabilistic Robotics table 5.6) and systematic bias
    alpha1: float = Field(0.005, ge=0)
    alpha2: float = Field(0.0005, ge=0)
    alpha3: float = Field(0.01, ge=0)
    alpha4: float = Field(0.0005, ge=0)
    scale_bias: float = Field(0.015, gt=-1, description="odometry distance = true × (1 + b)")
    heading_bias: float = Field(
        math.radians(0.15),
        description="heading drift per metre travelled [rad/m], counter-clockwise positive",
    )
    # laser (lasserDirection)
    scan_every: int = Field(1, ge=1, description="motion steps between scans")
    fov: float = Field(math.pi, gt=0, le=2 * math.pi, description="field of view [rad]")
    n_beams: int = Field(181, ge=1)
    max_range: float = Field(10.0, gt=0, description="no-hit readings return exactly this [m]")
    range_sigma: float = Field(0.01, ge=0, description="Gaussian range noise std [m]")
    dropout: float = Field(0.005, ge=0, le=1, description="probability a beam returns max_range")
    interlace: int = Field(
        1,
        ge=1,
        description="k > 1: scan j starts (j mod k)/k of a beam "
        "step later, keeping the beams up to +fov/2 (a SICK laser in "
        "interlaced mode); 1: every scan has the same beams",
    )

    @model_validator(mode="after")
    def _interlace_needs_a_step(self) -> SimConfig:
        if self.interlace > 1 and self.n_beams < 2:
            raise ValueError("interlace > 1 needs n_beams >= 2 (a beam step to shift by)")
        return self


def resolve(cfg: SimConfig | None, world_defaults: dict[str, Any]) -> SimConfig:
    """The configuration used for a world: explicit fields, then world defaults, then defaults."""
    if cfg is None:
        return SimConfig(**world_defaults)
    merged = dict(world_defaults)
    merged.update({k: getattr(cfg, k) for k in cfg.model_fields_set})
    # model_fields_set of the result then covers every field set by either source
    return SimConfig(**merged)
