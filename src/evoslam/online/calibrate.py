"""Odometry calibrated online from the scan matches: systematic errors out of the prior.

Wheel odometry errs systematically — a wheel radius a few per cent off (every step
too long or short), a heading that drifts with travel (uneven wheels) or with
turning (the wheelbase). The odometry error model of the front-end
(:func:`~evoslam.online.quality.odometry_cov`) describes random errors only, and
the front-end's search is centred on odometry's prediction with a motion prior
pulling towards it. Where a scan constrains little — along a corridor — that
prior carries the systematic error into the map: on a 250 m corridor with a
heading drift of 2° per metre, 8 % of it leaked into the front-end's headings
and bent the corridor into an arc; along a corridor's axis a scale error is all
there is.

So the matches that do constrain the motion measure odometry's errors: each
step's heading error ``Δθ_odo − Δθ_match = b·d + k·Δθ_match`` (d the travel, b a
drift per metre, k a turn scale) and its travel ``d_odo = c·d_match`` along
odometry's direction (c − 1 a scale error), weighted by the match's information in
that direction. A weighted least-squares estimate of (b, k) and c with exponential
forgetting over travel (``calibrate_length``; a weak prior at no error keeps it
at zero until the matches say otherwise) corrects each odometry step before the
front-end predicts from it.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from evoslam.geometry import wrap
from evoslam.online.quality import odometry_cov

Array = NDArray[np.float64]
PRIOR_B = 0.02  # rad per metre: the prior's standard deviation of the heading drift ...
PRIOR_K = 0.05  # ... of the turn scale error ...
PRIOR_S = 0.02  # ... and of the travel scale error
LIMITS = (0.1, 0.3, 0.2)  # the largest |b| [rad/m], |k| and |c − 1| the estimate may take
MIN_TRAVEL = 1e-3  # m: a step shorter than this says nothing of the scale


class OdometryCalibration:
    """Odometry's systematic errors, estimated from the matches (module docstring)."""

    def __init__(self, length: float, noise: tuple[float, float, float, float]) -> None:
        self.length = length
        self.noise = noise  # odometry's random error model (``motion.odom_noise``)
        self.h_info = np.zeros((2, 2))  # normal equations of (b, k), forgotten with travel
        self.h_vec = np.zeros(2)
        self.s_info = 0.0  # ... and of odometry's travel per metre matched, minus 1
        self.s_vec = 0.0
        self.b = self.k = 0.0  # odometry's heading error: b per metre, k per radian turned
        self.c = 1.0  # odometry's travel per metre
        self.steps = 0  # steps that entered the estimate

    def correct(self, step: Array) -> Array:
        """An odometry step (previous pose's frame) with the systematic errors taken out:
        the heading error b·d + k·Δθ removed, the translation divided by odometry's travel
        per metre. Its direction stays odometry's: whether a robot's odometry turns its
        translation by the heading error made along the way depends on how it integrates,
        and the scan constrains the direction across a corridor anyway."""
        d = math.hypot(step[0], step[1])
        dth = -(self.b * d + self.k * float(step[2]))
        return np.array([step[0] / self.c, step[1] / self.c, float(wrap(step[2] + dth))])

    def observe(self, odometry: Array, measured: Array, cov: Array) -> None:
        """One step: the raw odometry step, the step the matches measured (both in the
        previous pose's frame) and the measurement's covariance in that frame (3, 3).

        Odometry's errors are regressed on the measured motion, not the other way round,
        and weighted by the random error the error model gives the measured motion:
        odometry's own noise is in its heading and travel, and a regressor or a weight
        with that noise in it biases the fit (with odometry's turn as the regressor its
        noise made the turn scale −1 to −2 % on every building of the battery, where it
        is 0)."""
        noise = odometry_cov(measured, self.noise)
        d = math.hypot(measured[0], measured[1])
        forget = math.exp(-(d + 0.5 * abs(float(measured[2]))) / self.length)
        self.h_info *= forget
        self.h_vec *= forget
        self.s_info *= forget
        self.s_vec *= forget
        # heading: Δθ_odo − Δθ_match = b·d + k·Δθ_match
        a = np.array([d, float(measured[2])])
        var_th = float(cov[2, 2] + noise[2, 2])
        r = float(wrap(odometry[2] - measured[2]))
        self.h_info += np.outer(a, a) / var_th
        self.h_vec += a * r / var_th
        d_odo = math.hypot(odometry[0], odometry[1])
        if d_odo > MIN_TRAVEL:  # travel along odometry's direction: d_odo = c·d_match
            u = np.array([odometry[0], odometry[1]]) / d_odo
            var_par = float(u @ (cov[:2, :2] + noise[:2, :2]) @ u)
            par = float(u @ measured[:2])
            self.s_info += par * par / var_par
            self.s_vec += par * (d_odo - par) / var_par
        self.steps += 1
        info = self.h_info + np.diag([PRIOR_B**-2, PRIOR_K**-2])
        b, k = np.linalg.solve(info, self.h_vec)
        dc = self.s_vec / (self.s_info + PRIOR_S**-2)
        self.b = float(np.clip(b, -LIMITS[0], LIMITS[0]))
        self.k = float(np.clip(k, -LIMITS[1], LIMITS[1]))
        self.c = 1.0 + float(np.clip(dc, -LIMITS[2], LIMITS[2]))

    def report(self) -> dict[str, float]:
        """The estimate at the end: odometry's heading drift [rad/m], its turn and travel
        scale errors (0: none)."""
        return {
            "heading_per_metre": round(self.b, 6),
            "turn_scale": round(self.k, 6),
            "travel_scale": round(self.c - 1.0, 6),
        }
