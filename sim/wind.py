"""Wind for the simulator: a constant mean wind plus Ornstein-Uhlenbeck (first-order Gauss-Markov)
gusts per NED axis.

Why OU and not full Dryden: the Dryden longitudinal gust spectrum (MIL-F-8785C) is exactly a first-order
shaping filter, Phi(w) = sigma^2 2 L/(pi V) / (1 + (L w / V)^2), i.e. an OU process with time constant
tau = L / V; the lateral/vertical Dryden filters add a zero that matters only for aircraft handling
qualities, not for rotor power. We use tau = L / max(V_air, V_MIN) with the MIL-F-8785C low-altitude length
scale (L = 200 ft ~ 61 m below 1000 ft is the medium-altitude value; at low altitude L_u = h / (0.177 +
0.000823 h)^1.2). Multirotors fly slowly, so a fixed tau is simpler and well inside the uncertainty; the
default is tau = 2 s (L ~ 10 m at 5 m/s).

The process is discretised exactly: x_{k+1} = a x_k + sigma sqrt(1 - a^2) n_k, a = exp(-dt / tau), so the
stationary standard deviation is ``sigma`` at any step size. Normals come from a seeded Generator in blocks
(one call per block keeps the per-step cost to an index).
"""
from __future__ import annotations

import math

import numpy as np

#: Default gust correlation time [s] (see module doc: Dryden L/V for L ~ 10 m at 5 m/s).
DEFAULT_GUST_TAU_S = 2.0
#: Normals drawn per Generator call (amortises the call overhead over many steps).
_BLOCK = 4096


class Wind:
    """Mean wind + OU gusts, NED, m/s. ``sigma_m_s`` is the stationary gust standard deviation per
    horizontal axis; the vertical axis gets half of it (low-altitude turbulence is flatter,
    MIL-HDBK-1797 sigma_w < sigma_u near the ground)."""

    def __init__(self, mean_ned_m_s=(0.0, 0.0, 0.0), sigma_m_s: float = 0.0, *, tau_s: float = DEFAULT_GUST_TAU_S,
                 rng: np.random.Generator | None = None):
        mean = tuple(float(x) for x in mean_ned_m_s)
        if len(mean) != 3 or not all(math.isfinite(x) for x in mean):
            raise ValueError(f"wind mean must be 3 finite numbers, got {mean_ned_m_s!r}")
        if not (math.isfinite(sigma_m_s) and sigma_m_s >= 0):
            raise ValueError(f"turbulence sigma must be finite and >= 0, got {sigma_m_s!r}")
        if not (math.isfinite(tau_s) and tau_s > 0):
            raise ValueError(f"gust time constant must be > 0, got {tau_s!r}")
        self.mean = mean
        self.sigma = (float(sigma_m_s), float(sigma_m_s), 0.5 * float(sigma_m_s))
        self.tau_s = float(tau_s)
        self._rng = rng if rng is not None else np.random.default_rng(0)
        self._gust = [0.0, 0.0, 0.0]
        self._buf = np.empty((0, 3))
        self._i = 0
        self._dt = None
        self._a = 1.0
        self._b = (0.0, 0.0, 0.0)

    @property
    def turbulent(self) -> bool:
        return self.sigma[0] > 0

    @property
    def active(self) -> bool:
        return self.turbulent or any(x != 0.0 for x in self.mean)

    def step(self, dt_s: float) -> tuple[float, float, float]:
        """Advance the gusts by ``dt_s`` and return the wind now."""
        if not self.turbulent:
            return self.mean
        if dt_s != self._dt:
            self._dt = dt_s
            self._a = math.exp(-dt_s / self.tau_s)
            s = math.sqrt(1.0 - self._a * self._a)
            self._b = tuple(sig * s for sig in self.sigma)
        if self._i >= len(self._buf):
            self._buf = self._rng.standard_normal((_BLOCK, 3)).tolist()
            self._i = 0
        n = self._buf[self._i]
        self._i += 1
        g = self._gust
        a, b = self._a, self._b
        g[0] = a * g[0] + b[0] * n[0]
        g[1] = a * g[1] + b[1] * n[1]
        g[2] = a * g[2] + b[2] * n[2]
        m = self.mean
        return (m[0] + g[0], m[1] + g[1], m[2] + g[2])


__all__ = [
    "DEFAULT_GUST_TAU_S", "Wind"
]
