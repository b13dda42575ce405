"""The pack's temperature along a predicted flight, and R0(SoC, T) with it (docs/physics.md §5.2, §5.3, §6).

A cold pack warms by its own losses as it flies, so its resistance at the end is not the resistance now; near
empty it rises again. :class:`PackThermal` gives the block solver what it needs to carry both: the temperature
now and of the air, the pack's heat capacity and loss to the air, and the shape of R0(SoC, T) — each of them the
one formula of :mod:`powersvc.core.battery` (``r0_ohm_at``, ``pack_temperature_coefficients``), as the
simulator's truth uses them.

The members' R0 is given at one point (``r0_soc``, ``r0_temperature_c``: for the predictor the learned pack's
R0 where its flight ends, at the temperature measured now); along the flight it is that R0 times
``r0_ohm_at(shape, soc, T) / r0_ohm_at(shape, r0_soc, r0_temperature_c)``. An isothermal pack
(``thermal_mass_j_k`` = inf) at its SoC point is a constant R0 (no thermal model).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .. import battery as bat
from ..profile import BatteryParams

__all__ = ["PackThermal"]


@dataclass(frozen=True)
class PackThermal:
    """The pack's temperature and resistance shape for a forward-model run (scalars: one pack, all members)."""

    #: The pack's temperature now, degC.
    temperature_c: float
    #: The air it exchanges heat with, degC.
    ambient_c: float
    #: The shape of R0(SoC, T) and the thermal coefficients (``r0_low_soc_*``, ``r0_arrhenius_k``,
    #: ``r0_reference_c``, ``thermal_mass_j_k``, ``thermal_conductance_w_k``; scalar fields; its ``r0_ohm``
    #: is not used).
    pack: BatteryParams
    #: Where the members' R0 is given: SoC and temperature (degC).
    r0_soc: float
    r0_temperature_c: float

    def __post_init__(self):
        for name in ("temperature_c", "ambient_c", "r0_soc", "r0_temperature_c"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"PackThermal.{name} must be finite, got {getattr(self, name)}")

    @property
    def isothermal(self) -> bool:
        return self.pack.thermal_mass_j_k == math.inf

    def r0_factor(self, soc, temperature_c) -> np.ndarray:
        """R0 at ``soc`` and ``temperature_c`` over the members' R0 (broadcasts)."""
        ref = float(bat.r0_ohm_at(self.pack, self.r0_soc, self.r0_temperature_c))
        return np.asarray(bat.r0_ohm_at(self.pack, soc, temperature_c), dtype=float) / ref

    def step_coefficients(self, dt_s: float) -> tuple[float, float]:
        """(decay, K per J) of a step of ``dt_s`` with the heat held: T' - T_amb = decay (T - T_amb) + gain Q
        (:func:`battery.pack_temperature_coefficients`)."""
        return bat.pack_temperature_coefficients(self.pack, dt_s)
