"""Where inside a step the terminal voltage reaches the cutoff (docs/physics.md §6): the voltage margin
above the cutoff, and a regula-falsi search for its zero along a step whose state moves linearly."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import battery as bat
from ..profile import BatteryParams

__all__ = ["CROSSING_ITERS", "StepSegment", "CutoffLoad", "current_for_power_a", "cutoff_margin_v", "crossing_fraction"]

#: Regula-falsi (Illinois) iterations that place the cutoff inside its step: the voltage along a
#: step is nearly linear (one or two OCV table segments). Measured against 8 iterations: on the
#: solver tests' random packs 3 place it within 1e-4 s; on the live benchmark's predictions (60 s
#: steps, far sigma members with an inflated k_p) within 1.5 s at the p05/p95 members, exact at p50.
CROSSING_ITERS = 3


@dataclass(frozen=True, slots=True)
class StepSegment:
    """The pack state at the two ends of a step (or of a part of it): SoC and V_rc at ``a`` and ``b``, and R0
    where it varies along the flight (:class:`~.thermal.PackThermal`; None: the load's R0 throughout)."""

    soc_a: np.ndarray
    soc_b: np.ndarray
    v_rc_a_v: np.ndarray
    v_rc_b_v: np.ndarray
    r0_a_ohm: np.ndarray | None = None
    r0_b_ohm: np.ndarray | None = None

    def at(self, x) -> tuple[np.ndarray, np.ndarray]:
        """(SoC, V_rc) at fraction ``x`` of the way from ``a`` to ``b``."""
        return self.soc_a + x * (self.soc_b - self.soc_a), self.v_rc_a_v + x * (self.v_rc_b_v - self.v_rc_a_v)

    def r0_at(self, x) -> np.ndarray | None:
        """R0 at fraction ``x`` (linear between the ends; None where it does not vary)."""
        if self.r0_a_ohm is None:
            return None
        return self.r0_a_ohm + x * (self.r0_b_ohm - self.r0_a_ohm)

    def part(self, xa, xb) -> "StepSegment":
        """The part of this segment from fraction ``xa`` to ``xb``."""
        (sa, va), (sb, vb) = self.at(xa), self.at(xb)
        return StepSegment(sa, sb, va, vb, self.r0_at(xa), self.r0_at(xb))

    def load_at(self, load: "CutoffLoad", x) -> "CutoffLoad":
        """``load`` with this segment's R0 at fraction ``x`` where it varies."""
        r0 = self.r0_at(x)
        return load if r0 is None else CutoffLoad(r0, load.power_w, load.cutoff_v)


@dataclass(frozen=True, slots=True)
class CutoffLoad:
    """A demand on a pack and the voltage it must stay above: R0, the power and the cutoff, per member."""

    r0_ohm: np.ndarray
    power_w: np.ndarray
    cutoff_v: np.ndarray


def current_for_power_a(emf_v, r0_ohm, power_w):
    """The current that delivers ``power_w`` from E = ``emf_v`` through R0 where the demand is feasible
    (:func:`battery.root_current_a`; the block solver's ``errstate`` holds, infeasible points are found
    afterwards with :func:`battery.solve_current`)."""
    return bat.root_current_a(emf_v, emf_v * emf_v - 4.0 * r0_ohm * power_w, power_w)


def cutoff_margin_v(params: BatteryParams, soc, v_rc, load: CutoffLoad) -> np.ndarray:
    """Terminal voltage under ``load.power_w`` minus the cutoff [V] (:func:`battery.solve_current`'s voltage);
    -1 where the pack cannot deliver the demand (below the cutoff too); NaN where the demand or the
    state is unknown (as solve_current's NaN voltage: unknown is not at the cutoff). The only quantity
    the cutoff search needs, in a third of the operations of the full solve."""
    r0, power_w = load.r0_ohm, load.power_w
    e = bat.ocv_v(params, soc) - v_rc
    disc = e * e - 4.0 * r0 * power_w  # NaN exactly where the state, R0 or the demand is NaN
    v = e - r0 * bat.root_current_a(e, disc, power_w)
    return np.where((disc >= 0.0) & (e > 0.0), v - load.cutoff_v, np.where(np.isnan(disc), np.nan, -1.0))


def crossing_fraction(params: BatteryParams, seg: StepSegment, load: CutoffLoad, f_a, f_b) -> np.ndarray:
    """Fraction of a step at which the terminal voltage under ``load`` reaches its cutoff, with the
    state moving linearly along ``seg`` over the step.

    The OCV table is piecewise linear in SoC, so near the end of the discharge the voltage bends at
    every breakpoint: an interpolation in time between grid points misplaces the crossing by an
    error of the order of the step, whatever the scheme's order; here the voltage is the model's at
    every trial point. Where the voltage is still above the cutoff at the step's end (the demand
    changes there), the crossing is the step's end (1); where it is already below at the start, the
    start (0). ``f_a``/``f_b``: :func:`cutoff_margin_v` at the step's start and end under ``load``
    (already known to the caller)."""
    lo, hi = np.zeros_like(seg.soc_a), np.ones_like(seg.soc_a)
    f_lo, f_hi = f_a, f_b
    done = f_hi > 0
    side = np.zeros(seg.soc_a.shape, dtype=np.int8)
    for _ in range(CROSSING_ITERS):
        x = np.where(f_lo > f_hi, (lo * f_hi - hi * f_lo) / (f_hi - f_lo), 0.5 * (lo + hi))
        x = np.minimum(np.maximum(x, lo), hi)  # (np.clip's wrapper costs more than the clamp here)
        fx = cutoff_margin_v(params, *seg.at(x), seg.load_at(load, x))
        up = fx > 0  # still above: the crossing is later
        # Illinois: halve the retained end's value when the same end is kept twice (no stalling).
        f_hi = np.where(up & (side == 1), 0.5 * f_hi, f_hi)
        f_lo = np.where(~up & (side == -1), 0.5 * f_lo, f_lo)
        lo, f_lo = np.where(up, x, lo), np.where(up, fx, f_lo)
        hi, f_hi = np.where(up, hi, x), np.where(up, f_hi, fx)
        side = np.where(up, 1, -1).astype(np.int8)
    x = np.where(f_lo > f_hi, (lo * f_hi - hi * f_lo) / (f_hi - f_lo), 0.5 * (lo + hi))
    # Already at or below the cutoff at the start under this demand (it steps up inside the step):
    # the crossing is the step's start (early by less than a step, on the safe side).
    return np.where(done, 1.0, np.where(f_a > 0, np.minimum(np.maximum(x, 0.0), 1.0), 0.0))
