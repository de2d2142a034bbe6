"""Separable CMA-ES (Ros & Hansen 2008) in the box [-1, 1]^n: the core of `--method es` and of
HOM's mean search.

One mean point, λ Gaussian offspring around it per iteration; the mean moves to the
log-rank weighted mean of the best half, the step size follows the cumulative path
length (CSA) and a diagonal covariance learns per-coordinate scales. Offspring outside the
box are clipped and the update learns from the clipped steps (repair), so the mean, a convex
combination of offspring, stays inside. Offspring drawn by another proposal (HOM's drift
particles) may be mixed in: their steps are shortened to the length a Gaussian offspring
would typically have before the update (Hansen 2011, "Injecting external solutions into
CMA-ES"), so a long jump moves the mean without blowing up the step size.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


@dataclass
class SepCMA:
    n: int
    lam: int
    sigma: float
    mean: Array = field(init=False)
    diag: Array = field(init=False)  # the covariance's diagonal
    p_s: Array = field(init=False)
    p_c: Array = field(init=False)
    it: int = 0

    def __post_init__(self) -> None:
        n, mu = self.n, self.lam // 2
        w = np.log(mu + 0.5) - np.log(np.arange(1, mu + 1))
        self.w = w / w.sum()
        me = self.mu_eff = 1.0 / float(np.sum(self.w**2))
        self.c_s = (me + 2) / (n + me + 5)
        self.d_s = 1 + 2 * max(0.0, np.sqrt((me - 1) / (n + 1)) - 1) + self.c_s
        self.c_c = (4 + me / n) / (n + 4 + 2 * me / n)
        sep = (n + 2) / 3  # the diagonal model may learn faster than a full covariance
        self.c_1 = min(1.0, sep * 2 / ((n + 1.3) ** 2 + me))
        self.c_mu = min(1 - self.c_1, sep * 2 * (me - 2 + 1 / me) / ((n + 2) ** 2 + me))
        self.chi_n = np.sqrt(n) * (1 - 1 / (4 * n) + 1 / (21 * n**2))
        self.mean, self.diag = np.zeros(n), np.ones(n)
        self.p_s, self.p_c = np.zeros(n), np.zeros(n)

    def ask(self, rng: np.random.Generator, k: int | None = None) -> Array:
        """``k`` (default λ) Gaussian offspring around the mean, clipped to the box."""
        z = rng.normal(size=(self.lam if k is None else k, self.n))
        return np.clip(self.mean + self.sigma * np.sqrt(self.diag) * z, -1.0, 1.0)

    def tell(self, x: Array, values: Array, injected: NDArray[np.bool_] | None = None) -> None:
        """Update from λ scored offspring ``x`` (higher ``values`` are better)."""
        self.it += 1
        y = (x - self.mean) / self.sigma
        if injected is not None and injected.any():
            length = np.linalg.norm(y[injected] / np.sqrt(self.diag), axis=1)
            cap = np.sqrt(self.n) + 2 * self.n / (self.n + 2)
            y[injected] *= np.minimum(1.0, cap / np.maximum(length, 1e-12))[:, None]
        y = y[np.argsort(-values, kind="stable")[: len(self.w)]]
        y_w = self.w @ y
        self.mean = self.mean + self.sigma * y_w
        self.p_s = (1 - self.c_s) * self.p_s + np.sqrt(
            self.c_s * (2 - self.c_s) * self.mu_eff
        ) * y_w / np.sqrt(self.diag)
        norm = float(np.linalg.norm(self.p_s))
        h_s = (
            norm / np.sqrt(1 - (1 - self.c_s) ** (2 * self.it))
            < (1.4 + 2 / (self.n + 1)) * self.chi_n
        )
        self.p_c = (1 - self.c_c) * self.p_c + h_s * np.sqrt(
            self.c_c * (2 - self.c_c) * self.mu_eff
        ) * y_w
        self.diag = (
            (1 - self.c_1 - self.c_mu) * self.diag
            + self.c_1 * (self.p_c**2 + (not h_s) * self.c_c * (2 - self.c_c) * self.diag)
            + self.c_mu * (self.w @ y**2)
        )
        self.sigma *= float(np.exp(self.c_s / self.d_s * (norm / self.chi_n - 1)))
