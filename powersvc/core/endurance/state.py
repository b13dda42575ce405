"""The state the endurance solvers carry per batch member, and the pack's fields spread over the batch."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .. import battery as bat
from ..profile import BatteryParams
from .stop import reserve_stop

__all__ = ["PackArrays", "MemberState", "full_batch"]


def full_batch(x, shape: tuple[int, ...]) -> np.ndarray:
    """``x`` broadcast to the batch ``shape``, as a new float array (written in place by the solvers)."""
    return np.broadcast_to(np.asarray(x, dtype=float), shape).copy()


@dataclass(frozen=True, slots=True)
class PackArrays:
    """The pack fields the solvers compare against, one entry per batch member."""

    capacity_ah: np.ndarray
    cutoff_v: np.ndarray
    #: The charge left at which the first of the reserves (Ah, SoC, Wh) is reached, and its reason
    #: code (:func:`.stop.reserve_stop`).
    reserve_ah: np.ndarray
    reserve_reason: np.ndarray
    #: R0 after the ``battery_resistance`` effect (:func:`battery.effective_circuit`).
    r0_ohm: np.ndarray

    @classmethod
    def of(cls, params: BatteryParams, r0_ohm, shape: tuple[int, ...]) -> "PackArrays":
        cap = full_batch(params.capacity_ah, shape)
        stop = reserve_stop(params, cap)
        return cls(cap, full_batch(params.cutoff_voltage_v, shape), full_batch(stop.charge_ah, shape),
                   np.broadcast_to(stop.reason, shape).copy(), full_batch(r0_ohm, shape))


@dataclass(slots=True)
class MemberState:
    """Per member: the pack state, and once the member's flight has ended, when and why.

    The solvers write ended members in place; members still flying carry their state on. ``v_prev_v``,
    ``dq_prev_ah`` and ``de_prev_wh`` are the checked voltage and the charge and energy of the last
    step taken (a cutoff found at the next step's start is interpolated back into that step).
    """

    soc: np.ndarray
    v_rc_v: np.ndarray
    charge_ah: np.ndarray
    energy_wh: np.ndarray
    time_s: np.ndarray
    reason: np.ndarray
    v_prev_v: np.ndarray
    dq_prev_ah: np.ndarray
    de_prev_wh: np.ndarray
    #: The pack's temperature, degC (NaN: not carried, :class:`~.thermal.PackThermal`).
    temperature_c: np.ndarray

    @classmethod
    def at_start(cls, start: bat.BatteryState, rc_on: bool, shape: tuple[int, ...],
                 temperature_c: float = math.nan) -> "MemberState":
        """Every member flying from ``start`` (V_rc = 0 without the RC pair) at ``temperature_c``."""
        return cls(
            soc=full_batch(start.soc, shape), v_rc_v=full_batch(start.v_rc_v if rc_on else 0.0, shape),
            charge_ah=full_batch(start.consumed_ah, shape), energy_wh=full_batch(start.consumed_wh, shape),
            time_s=np.full(shape, np.nan), reason=np.zeros(shape, dtype=np.int8),
            v_prev_v=np.full(shape, np.nan), dq_prev_ah=np.zeros(shape), de_prev_wh=np.zeros(shape),
            temperature_c=np.full(shape, float(temperature_c)),
        )

    def end_at_reserve_already(self, pack: PackArrays) -> np.ndarray:
        """Members at or below a reserve at the start end there at t = 0; returns which."""
        at_res = self.soc * pack.capacity_ah <= pack.reserve_ah + bat.CHARGE_TOLERANCE_AH
        self.reason[at_res] = pack.reserve_reason[at_res]
        self.time_s[at_res] = 0.0
        return at_res
