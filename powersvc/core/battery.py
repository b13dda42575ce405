"""Battery pack equivalent circuit: OCV(SoC) + R0 + one RC pair, vectorised over a batch of packs.

    V = OCV(SoC) - V_rc - R0(SoC, T) I
    dV_rc/dt = I / C1 - V_rc / (R1 C1)
    dSoC/dt = -I / (3600 Q_Ah)

(Plett, Battery Management Systems vol. 1 (2015), ch. 2, the "Thevenin" model; the catalog term
``battery_resistance``.) Current is positive on discharge. OCV(SoC) is the pack's own curve when
its profile gives one, else its chemistry's table (``BatteryParams.ocv_curve_v_per_cell``, the one
accessor). R0(SoC, T) is :func:`r0_ohm_at` (rising near empty and in the cold; the profile's R0
where the coefficients are 0, the default).

Every function broadcasts with numpy: the state fields and, for a batch of different packs, the
numeric fields of :class:`~powersvc.core.profile.BatteryParams` may be arrays of one common shape
(``dataclasses.replace(params, r0_ohm=np.array([...]))``); ``chemistry`` stays a scalar. The
time step holds the current constant over ``dt`` and integrates the RC pair exactly for that
current (zero-order hold), so the step is exact for piecewise-constant current at any ``dt``.
"""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from .effects import EffectConfig
from .profile import KELVIN_AT_0_C, BatteryParams
from .units import S_PER_H

__all__ = [
    "R0_MIN_OHM", "CHARGE_TOLERANCE_AH", "BatteryState", "initial_state", "ocv_v", "docv_dsoc_v", "r0_ohm_at",
    "root_current_a", "solve_current", "Circuit", "effective_circuit", "rc_decay", "step", "step_current",
    "terminal_voltage_v", "cutoff_reached", "remaining_charge_ah", "reserve_reached", "remaining_fraction",
    "pack_heat_w", "pack_temperature_rate_c_s", "pack_temperature_step_c", "pack_temperature_coefficients",
]

#: Below this pack resistance the quadratic is replaced by its R0 -> 0 limit I = P / E (the
#: rationalised root used below is exact at R0 = 0 anyway; this only guards the max-power point).
R0_MIN_OHM = 1e-12
#: Charge comparisons (reserve) tolerate float rounding of SoC x capacity: 1 uAh is far below any
#: coulomb counter's resolution (MAVLink reports mAh).
CHARGE_TOLERANCE_AH = 1e-9


@dataclass(frozen=True)
class BatteryState:
    """State of one pack or of a batch (arrays of one shape)."""

    #: State of charge, 0..1 of the rated capacity.
    soc: Any
    #: Voltage across the RC pair (polarisation), V, positive on discharge.
    v_rc_v: Any
    #: Charge drawn since the start, Ah.
    consumed_ah: Any
    #: Energy delivered at the terminals since the start, Wh.
    consumed_wh: Any


def initial_state(params: BatteryParams, soc=None) -> BatteryState:
    """Pack at rest (no polarisation) at ``soc`` (default: the profile's ``initial_soc``)."""
    s = np.asarray(params.initial_soc if soc is None else soc, dtype=float)
    zeros = np.zeros(np.broadcast_shapes(s.shape, np.shape(params.capacity_ah)))
    return BatteryState(soc=s + zeros, v_rc_v=zeros.copy(), consumed_ah=zeros.copy(), consumed_wh=zeros.copy())


# --------------------------------------------------------------------------------------------
#: The per-cell OCV curves as read-only arrays, made once per curve (the predictor looks them up
#: a dozen times per prediction). Keyed by the curve's tuples, so a pack's own curve is cached too.
_TABLE_ARRAYS: dict[tuple[tuple[float, ...], tuple[float, ...]], tuple[np.ndarray, np.ndarray]] = {}


def _table(params: BatteryParams) -> tuple[np.ndarray, np.ndarray]:
    # Per-cell table times cells_series equals BatteryParams.ocv_table (interpolation is linear
    # in the ordinates) but also works when cells_series is an array (a batch of packs).
    curve = params.ocv_curve_v_per_cell
    t = _TABLE_ARRAYS.get(curve)
    if t is None:
        t = (np.array(curve[0], dtype=float), np.array(curve[1], dtype=float))
        for a in t:
            a.setflags(write=False)
        _TABLE_ARRAYS[curve] = t
    return t


def _is_scalar(*xs) -> bool:
    """True when every argument is a plain number (a 0-d array counts): the float paths apply."""
    return all(isinstance(x, (float, int)) or (isinstance(x, np.ndarray | np.generic) and x.ndim == 0) for x in xs)


def _ocv_float(params: BatteryParams, cells: float, soc: float) -> float:
    """:func:`ocv_v` of one pack at one SoC on floats (the simulator asks at 50 Hz): the same
    linear interpolation, held at the ends, NaN for NaN."""
    xs, ys = params.ocv_curve_v_per_cell
    if soc != soc:
        return math.nan
    if soc <= xs[0]:
        return ys[0] * cells
    if soc >= xs[-1]:
        return ys[-1] * cells
    j = bisect.bisect_right(xs, soc) - 1
    slope = (ys[j + 1] - ys[j]) / (xs[j + 1] - xs[j])
    return (slope * (soc - xs[j]) + ys[j]) * cells


def ocv_v(params: BatteryParams, soc):
    """Open-circuit voltage of the pack [V] at ``soc`` (table interpolation, held at the ends)."""
    if not (type(soc) is np.ndarray and soc.ndim) and _is_scalar(soc, params.cells_series):  # arrays: no scan
        return np.float64(_ocv_float(params, float(params.cells_series), float(soc)))
    soc_t, v_t = _table(params)
    cells = params.cells_series
    return np.interp(soc, soc_t, v_t) * (cells if isinstance(cells, int | float) else np.asarray(cells, dtype=float))


def docv_dsoc_v(params: BatteryParams, soc):
    """Slope dOCV/dSoC of the pack [V per unit SoC] of the table segment containing ``soc``.

    Zero outside [0, 1] where :func:`ocv_v` is held constant; at a breakpoint the right segment.
    """
    soc_t, v_t = _table(params)
    s = np.asarray(soc, dtype=float)
    slopes = np.diff(v_t) / np.diff(soc_t)
    idx = np.clip(np.searchsorted(soc_t, s, side="right") - 1, 0, len(slopes) - 1)
    inside = (s >= soc_t[0]) & (s <= soc_t[-1])
    return np.where(inside, slopes[idx], 0.0) * np.asarray(params.cells_series, dtype=float)


# --------------------------------------------------------------------------------------------
def _r0_float(params: BatteryParams, soc, temperature_c) -> float:
    """:func:`r0_ohm_at` of one pack on floats (the simulator asks at 50 Hz)."""
    r0 = float(params.r0_ohm)
    gain, k = float(params.r0_low_soc_gain), float(params.r0_arrhenius_k)
    if gain != 0.0 and soc is not None:
        r0 *= 1.0 + gain * math.exp(-max(float(soc), 0.0) / float(params.r0_low_soc_scale))
    if k != 0.0 and temperature_c is not None:
        t_c = float(temperature_c)
        if t_c == t_c and t_c > -KELVIN_AT_0_C:
            r0 *= math.exp(k * (1.0 / (t_c + KELVIN_AT_0_C) - 1.0 / (float(params.r0_reference_c) + KELVIN_AT_0_C)))
    return r0


def r0_ohm_at(params: BatteryParams, soc, temperature_c=None):
    """Ohmic resistance R0 of the pack [ohm] at ``soc`` and ``temperature_c`` [degC]: THE formula.

        R0(SoC, T) = R0 (1 + g exp(-max(SoC, 0) / s)) exp(k (1 / T - 1 / T_ref))   (T in kelvin)

    g = ``r0_low_soc_gain``, s = ``r0_low_soc_scale``, k = ``r0_arrhenius_k`` (Ea / R),
    T_ref = ``r0_reference_c``; docs/physics.md "Resistance near empty and in the cold" gives the
    sources. With g = k = 0 (the defaults) this is ``params.r0_ohm`` itself, untouched.
    ``soc`` None leaves the SoC term out; ``temperature_c`` None or NaN (unknown) is T_ref. NaN SoC
    gives NaN where g > 0 (unknown stays unknown). Broadcasts like the rest of the module.
    """
    gain, k = params.r0_low_soc_gain, params.r0_arrhenius_k
    if type(gain) is float and type(k) is float:  # noqa: E721 (plain floats: the cheap paths)
        if gain == 0.0 and k == 0.0:
            return params.r0_ohm
        if _is_scalar(params.r0_ohm, params.r0_low_soc_scale, params.r0_reference_c) and (
                soc is None or _is_scalar(soc)) and (temperature_c is None or _is_scalar(temperature_c)):
            return np.float64(_r0_float(params, soc, temperature_c))
    r0 = np.asarray(params.r0_ohm, dtype=float)
    g = np.asarray(gain, dtype=float)
    if soc is not None:
        s = np.maximum(np.asarray(soc, dtype=float), 0.0)
        r0 = r0 * np.where(g == 0.0, 1.0, 1.0 + g * np.exp(-s / np.asarray(params.r0_low_soc_scale, dtype=float)))
    if temperature_c is not None:
        kk = np.asarray(k, dtype=float)
        t_ref_k = np.asarray(params.r0_reference_c, dtype=float) + KELVIN_AT_0_C
        t_k = np.asarray(temperature_c, dtype=float) + KELVIN_AT_0_C
        t_k = np.where(np.isfinite(t_k) & (t_k > 0.0), t_k, t_ref_k)
        r0 = r0 * np.where(kk == 0.0, 1.0, np.exp(kk * (1.0 / t_k - 1.0 / t_ref_k)))
    return r0


# --------------------------------------------------------------------------------------------
def root_current_a(emf_v, disc_v2, power_w):
    """The physical root of P = (E - R0 I) I: I = 2 P / (E + sqrt(E^2 - 4 R0 P)), ``disc_v2`` = E^2 - 4 R0 P
    (the one place of this formula; exact where ``disc_v2`` >= 0, the discriminant clipped at 0 elsewhere).
    No checks and no ``errstate``: for the solvers that iterate on it (:mod:`endurance`) and hold one."""
    return 2.0 * power_w / (emf_v + np.sqrt(np.maximum(disc_v2, 0.0)))


def solve_current(ocv_v, v_rc_v, r0_ohm, power_w):
    """Current that delivers ``power_w`` at the terminals: P = V I with V = OCV - V_rc - R0 I.

    I = (E - sqrt(E^2 - 4 R0 P)) / (2 R0), E = OCV - V_rc, computed in the rationalised form
    I = 2 P / (E + sqrt(E^2 - 4 R0 P)), which is exact and finite at R0 = 0 (I = P / E).
    Where E^2 < 4 R0 P the pack cannot deliver the power (``feasible`` False): the current is the
    maximum-power point I = E / (2 R0), V = E / 2. Returns (current_a, voltage_v, feasible).
    """
    e = np.asarray(ocv_v, dtype=float) - np.asarray(v_rc_v, dtype=float)
    r0 = np.asarray(r0_ohm, dtype=float)
    p = np.asarray(power_w, dtype=float)
    disc = e * e - 4.0 * r0 * p
    feasible = (disc >= 0.0) & (e > 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        i_ok = np.where(feasible, root_current_a(e, disc, p), 0.0)
        # Max-power point; with R0 = 0 and E <= 0 there is no current that helps: none flows.
        i_max = np.where(r0 > R0_MIN_OHM, np.maximum(e, 0.0) / (2.0 * r0), 0.0)
    current = np.where(feasible, i_ok, i_max)
    voltage = e - r0 * current
    # NaN power (or state) is unknown, not infeasible: NaN current and voltage, and not flagged
    # infeasible (``feasible`` is False only where the power is known to exceed the maximum).
    nan = np.isnan(p) | np.isnan(e) | np.isnan(r0)
    current = np.where(nan, np.nan, current)
    voltage = np.where(nan, np.nan, voltage)
    return current, voltage, feasible | nan


class Circuit(NamedTuple):
    """The equivalent circuit in force: R0, the RC pair (R1, C1) and whether the pair is modelled."""

    r0_ohm: Any
    r1_ohm: Any
    c1_f: Any
    rc_on: bool


def effective_circuit(params: BatteryParams, effects: EffectConfig | None, *, soc=None, temperature_c=None) -> Circuit:
    """The circuit of ``params`` after the ``battery_resistance`` effect (the catalog term, see the module doc).

    ``effects=None`` means the full circuit as parameterised (R0 scale 1); a config with
    ``battery_resistance`` off means an ideal source (R0 = 0, no RC pair). R0 is
    :func:`r0_ohm_at` at ``soc`` and ``temperature_c`` (None: that term left out, see there).
    """
    if effects is not None and not effects.is_on("battery_resistance"):
        return Circuit(np.asarray(0.0), 0.0, params.rc_c1_f, False)
    r0 = np.asarray(r0_ohm_at(params, soc, temperature_c), dtype=float)
    if effects is None:
        return Circuit(r0, params.rc_r1_ohm, params.rc_c1_f, True)
    scale = effects.get("battery_resistance", "r0_scale")
    return Circuit(r0 * scale, params.rc_r1_ohm, params.rc_c1_f, True)


def rc_decay(r1_ohm, c1_f, dt_s: float):
    """Zero-order-hold factor of the RC pair over ``dt_s``: V_rc' = V_rc d + R1 I (1 - d), d = exp(-dt / (R1 C1)).

    Exact for a current held constant over the step; d = 0 without the pair (R1 = 0: V_rc = R1 I = 0).
    """
    r1 = np.asarray(r1_ohm, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(r1 > 0, np.exp(-dt_s / (r1 * np.asarray(c1_f, dtype=float))), 0.0)


def _advance(params: BatteryParams, state: BatteryState, current, voltage, dt_s, circuit: Circuit) -> BatteryState:
    """Exact zero-order-hold update of ``state`` for one step of length ``dt_s`` at constant ``current``
    (``voltage``: the terminal voltage at the step's start)."""
    cap_ah = np.asarray(params.capacity_ah, dtype=float)
    dq_ah = current * dt_s / S_PER_H
    soc_new = state.soc - dq_ah / cap_ah
    if circuit.rc_on:
        r1 = np.asarray(circuit.r1_ohm, dtype=float)
        decay = rc_decay(r1, circuit.c1_f, dt_s)
        v_rc_new = state.v_rc_v * decay + r1 * current * (1.0 - decay)
    else:
        v_rc_new = np.zeros_like(state.v_rc_v)
    # Energy at the terminals: V I dt. V is the terminal voltage at the start of the step; over
    # the step V drifts with SoC and V_rc (second order in dt), see docs/physics.md.
    return BatteryState(soc_new, v_rc_new, state.consumed_ah + dq_ah, state.consumed_wh + voltage * current * dt_s / S_PER_H)


def _rc_voltage_v(state: BatteryState, rc_on: bool) -> np.ndarray:
    """The RC pair's voltage as an array, zero where the circuit has no RC pair."""
    v_rc = np.asarray(state.v_rc_v, dtype=float)
    return v_rc if rc_on else np.zeros_like(v_rc)


def _step_float(params: BatteryParams, state: BatteryState, power_w: float, dt_s: float, circuit: Circuit):
    """:func:`step` of one pack on floats: the same equations in the same order (the simulator steps
    one pack at 50 Hz, where numpy's per-call cost would dominate). Tested equal to the array path.
    ``circuit``: :func:`effective_circuit` on floats."""
    r0, r1, c1, rc_on = circuit
    soc, v_rc = float(state.soc), float(state.v_rc_v) if rc_on else 0.0
    e = _ocv_float(params, float(params.cells_series), soc) - v_rc
    p = float(power_w)
    if p != p or e != e or r0 != r0:
        current = voltage = math.nan
        feasible = True  # unknown, not infeasible (see solve_current)
    else:
        disc = e * e - 4.0 * r0 * p
        feasible = disc >= 0.0 and e > 0.0
        if feasible:
            current = 2.0 * p / (e + math.sqrt(disc))
        else:
            current = max(e, 0.0) / (2.0 * r0) if r0 > R0_MIN_OHM else 0.0
        voltage = e - r0 * current
    cap = float(params.capacity_ah)
    dq_ah = current * dt_s / S_PER_H
    soc_new = soc - dq_ah / cap
    if rc_on:
        decay = math.exp(-dt_s / (r1 * c1)) if r1 > 0 else 0.0
        v_rc_new = v_rc * decay + r1 * current * (1.0 - decay)
    else:
        v_rc_new = 0.0
    new = BatteryState(np.float64(soc_new), np.float64(v_rc_new), np.float64(float(state.consumed_ah) + dq_ah),
                       np.float64(float(state.consumed_wh) + voltage * current * dt_s / S_PER_H))
    return new, np.float64(current), np.float64(voltage), np.bool_(feasible)


def step(params: BatteryParams, state: BatteryState, power_w, dt_s: float, *, effects: EffectConfig | None = None,
         temperature_c=None):
    """Draw ``power_w`` for ``dt_s``. Returns (new_state, current_a, voltage_v, feasible).

    The current is solved from P = V I at the start of the step and held over the step. Where the
    power is infeasible the pack delivers its maximum power (current at the max-power point). R0 is
    :func:`r0_ohm_at` at the step's starting SoC and ``temperature_c`` (None: the reference).
    """
    circuit = effective_circuit(params, effects, soc=state.soc, temperature_c=temperature_c)
    r0, r1, c1, rc_on = circuit
    if _is_scalar(state.soc, state.v_rc_v, state.consumed_ah, state.consumed_wh, power_w, r0, r1, c1,
                  params.capacity_ah, params.cells_series) and params.capacity_ah > 0:  # degenerate packs: numpy's rules
        return _step_float(params, state, power_w, float(dt_s), Circuit(float(r0), float(r1), float(c1), rc_on))
    v_rc = _rc_voltage_v(state, rc_on)
    current, voltage, feasible = solve_current(ocv_v(params, state.soc), v_rc, r0, power_w)
    start = BatteryState(np.asarray(state.soc, dtype=float), v_rc, state.consumed_ah, state.consumed_wh)
    return _advance(params, start, current, voltage, dt_s, circuit), current, voltage, feasible


def step_current(params: BatteryParams, state: BatteryState, current_a, dt_s: float, *,
                 effects: EffectConfig | None = None, temperature_c=None):
    """Draw ``current_a`` for ``dt_s``. Returns (new_state, voltage_v at the start of the step);
    R0 as in :func:`step`."""
    circuit = effective_circuit(params, effects, soc=state.soc, temperature_c=temperature_c)
    v_rc = _rc_voltage_v(state, circuit.rc_on)
    current = np.asarray(current_a, dtype=float)
    voltage = ocv_v(params, state.soc) - v_rc - circuit.r0_ohm * current
    start = BatteryState(np.asarray(state.soc, dtype=float), v_rc, state.consumed_ah, state.consumed_wh)
    return _advance(params, start, current, voltage, dt_s, circuit), voltage


def terminal_voltage_v(params: BatteryParams, state: BatteryState, current_a, *, effects: EffectConfig | None = None,
                       temperature_c=None):
    """Terminal voltage [V] of the pack in ``state`` while ``current_a`` flows (R0 as in :func:`step`)."""
    r0, _, _, rc_on = effective_circuit(params, effects, soc=state.soc, temperature_c=temperature_c)
    v_rc = np.asarray(state.v_rc_v, dtype=float) if rc_on else 0.0
    return ocv_v(params, state.soc) - v_rc - r0 * np.asarray(current_a, dtype=float)


def cutoff_reached(params: BatteryParams, voltage_v):
    """True where the terminal voltage is at or below the cutoff (NaN voltage: False, unknown)."""
    v = np.asarray(voltage_v, dtype=float)
    return v <= np.asarray(params.cutoff_voltage_v, dtype=float)


def remaining_charge_ah(params: BatteryParams, state: BatteryState):
    """Charge left in the pack [Ah] (SoC x capacity)."""
    return np.asarray(state.soc, dtype=float) * np.asarray(params.capacity_ah, dtype=float)


def reserve_reached(params: BatteryParams, state: BatteryState):
    """True where the charge left is at or below the reserve."""
    return remaining_charge_ah(params, state) <= np.asarray(params.reserve_ah, dtype=float) + CHARGE_TOLERANCE_AH


def remaining_fraction(params: BatteryParams, state: BatteryState):
    """Usable fraction left above the reserve, 0..1."""
    if _is_scalar(state.soc, params.capacity_ah, params.reserve_ah) and params.capacity_ah > params.reserve_ah:
        cap, res = float(params.capacity_ah), float(params.reserve_ah)
        f = (float(state.soc) * cap - res) / (cap - res)
        return np.float64(f if f != f else min(max(f, 0.0), 1.0))
    cap = np.asarray(params.capacity_ah, dtype=float)
    res = np.asarray(params.reserve_ah, dtype=float)
    return np.clip((remaining_charge_ah(params, state) - res) / (cap - res), 0.0, 1.0)


# --------------------------------------------------------------------------------------------
# Pack temperature: one lumped thermal mass heated by the circuit's losses and cooled by the air
# (docs/physics.md §5.3):  C_th dT/dt = Q - G (T - T_amb),  Q = I (OCV - V).
def pack_heat_w(current_a, ocv_v, voltage_v):
    """Heat the pack generates [W]: I (OCV - V) = R0 I^2 + V_rc I, the irreversible heat of Bernardi,
    Pawlikowski & Newman (J. Electrochem. Soc. 132 (1985) 5); the reversible (entropic) term is left
    out. Floats in, a float out; arrays broadcast. NaN where anything is unknown."""
    return current_a * (ocv_v - voltage_v)


def pack_temperature_rate_c_s(params: BatteryParams, temperature_c, ambient_c, heat_w):
    """dT/dt [K/s] = (Q - G (T - T_amb)) / C_th with C_th = ``thermal_mass_j_k`` and G =
    ``thermal_conductance_w_k``: 0 for an isothermal pack (C_th = inf)."""
    return (heat_w - params.thermal_conductance_w_k * (temperature_c - ambient_c)) / params.thermal_mass_j_k


def pack_temperature_coefficients(params: BatteryParams, dt_s: float) -> tuple[float, float]:
    """:func:`pack_temperature_step_c` as a linear recurrence, for the solvers that carry the temperature of a
    batch along a grid: T' - T_amb = d (T - T_amb) + g Q with d = exp(-G dt / C_th) and g = (1 - d) / G (the
    same T_eq + (T - T_eq) d), g = dt / C_th without cooling; (1, 0) for an isothermal pack. Returns (d, g)."""
    c_th, g = float(params.thermal_mass_j_k), float(params.thermal_conductance_w_k)
    if c_th == math.inf:
        return 1.0, 0.0
    if g == 0.0:
        return 1.0, dt_s / c_th
    d = math.exp(-g * dt_s / c_th)
    return d, (1.0 - d) / g


def pack_temperature_step_c(params: BatteryParams, temperature_c: float, ambient_c: float, heat_w: float,
                            dt_s: float) -> float:
    """Pack temperature [degC] after ``dt_s`` of :func:`pack_temperature_rate_c_s` with the heat held
    constant (zero-order hold, exact like the RC pair): T' = T_eq + (T - T_eq) exp(-G dt / C_th),
    T_eq = T_amb + Q / G; without cooling (G = 0) T' = T + Q dt / C_th. Floats (the simulator's
    50 Hz path). An unknown heat (NaN: no current flows in the model) counts as none: the pack cools."""
    c_th, g = float(params.thermal_mass_j_k), float(params.thermal_conductance_w_k)
    t, t_amb, q = float(temperature_c), float(ambient_c), float(heat_w)
    if c_th == math.inf:
        return t
    if q != q:
        q = 0.0
    if g == 0.0:
        return t + q * dt_s / c_th
    t_eq = t_amb + q / g
    return t_eq + (t - t_eq) * math.exp(-g * dt_s / c_th)
