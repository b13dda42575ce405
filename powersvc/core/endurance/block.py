"""One block of the block solver (docs/physics.md §6): ``block_steps`` steps of every member still
flying, their currents iterated together to the fixed point of the discrete model, then every
voltage the end-of-flight events need."""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from scipy.signal import lfilter  # the RC pair's linear recurrence along a block, in C

from .. import battery as bat
from ..effects import EffectConfig
from ..profile import BatteryParams
from ..units import S_PER_H
from .crossing import current_for_power_a
from .demand import PiecewiseDemand, leg_power, step_power
from .result import DEFAULT_MAX_S
from .state import MemberState, PackArrays
from .thermal import PackThermal

__all__ = [
    "BLOCK_STEPS", "RC_SCALED_MAX_EXPONENT", "BLOCK_CURRENT_RTOL", "BLOCK_CURRENT_ATOL_A", "BLOCK_MAX_ITERS",
    "SCHEMES", "STEPS_LEFT_ROUNDING", "BlockOptions", "BlockModel", "BlockClock", "Block", "BlockSolution",
    "open_block", "solve_block",
]

#: Steps solved together by :func:`simulate_piecewise_to_cutoff` (one block of the time grid; members
#: still flying at its end continue in the next). The predictor aims at ~100 steps per run, so one
#: block usually holds every member's cutoff.
BLOCK_STEPS = 128
#: Largest block length in RC time constants (h kb / tau) for which the block solver's RC pair uses the
#: scaled cumulative sum: its terms reach exp(this) x R1 x current, far inside the float range (1e308).
RC_SCALED_MAX_EXPONENT = 300.0
#: Fixed-point iteration of a block stops when no current moves by more than this fraction of itself
#: (plus ``BLOCK_CURRENT_ATOL_A``): the time to cutoff then carries a relative error of the same order,
#: 0.02 s in a 30 min flight, far below anything reported (and below MAVLink's 10 mA current resolution).
BLOCK_CURRENT_RTOL = 1e-5
BLOCK_CURRENT_ATOL_A = 1e-9
#: Bound on the iterations of one block. Iteration m is exact for the first m steps (the system is
#: causal), so a block's step count of iterations always converges; in practice 3-6 do.
BLOCK_MAX_ITERS = BLOCK_STEPS + 1
#: "zoh" holds a step's start current over the step; "trapezoid" the mean of its start and end currents.
SCHEMES = ("zoh", "trapezoid")
#: Steps left to the horizon after a block: (horizon - t) / step rounded up, less this slack so that a
#: quotient a rounding error above an integer does not add a step.
STEPS_LEFT_ROUNDING = 1e-9


@dataclass(frozen=True, eq=False)
class BlockOptions:
    """How :func:`simulate_piecewise_to_cutoff` solves (see its doc for each field; compared by identity: it
    may hold an array)."""

    max_s: float = DEFAULT_MAX_S
    #: (B, k) terminal voltage guess at the first block's steps (a warm start), or None.
    voltage_guess_v: np.ndarray | None = None
    scheme: str = "zoh"
    block_steps: int = BLOCK_STEPS
    block_growth: float = 1.0
    current_rtol: float = BLOCK_CURRENT_RTOL

    def check(self) -> None:
        if self.scheme not in SCHEMES:
            raise ValueError(f"scheme must be 'zoh' or 'trapezoid', got {self.scheme!r}")
        if not (self.block_growth >= 1.0 and (self.scheme == "trapezoid" or self.block_growth == 1.0)):
            raise ValueError(f"block_growth must be >= 1 (and 1 for 'zoh'), got {self.block_growth}")


@dataclass(frozen=True)
class BlockModel:
    """What stays fixed over a run: pack, demand, the RC pair (one scalar pair), the scheme."""

    params: BatteryParams
    demand: PiecewiseDemand
    pack: PackArrays
    rc_on: bool
    r1_ohm: float
    c1_f: float
    #: R1 C1, 0 without the pair.
    tau_rc_s: float
    options: BlockOptions
    #: The pack's temperature and R0(SoC, T) along the flight (None: R0 constant, ``pack.r0_ohm``).
    thermal: PackThermal | None = None

    @classmethod
    def of(cls, params: BatteryParams, demand: PiecewiseDemand, effects: EffectConfig | None,
           options: BlockOptions, thermal: PackThermal | None = None) -> "BlockModel":
        r0, r1, c1, rc_on = bat.effective_circuit(params, effects)
        if np.ndim(r1) or np.ndim(c1):
            raise ValueError("simulate_piecewise_to_cutoff needs one scalar RC pair (R1, C1) for the batch")
        r1 = float(r1) if rc_on else 0.0
        tau_rc = r1 * float(c1) if r1 > 0 else 0.0
        options.check()
        return cls(params, demand, PackArrays.of(params, r0, (demand.n_members,)), rc_on, r1, c1, tau_rc, options,
                   thermal)

    @property
    def trapezoid(self) -> bool:
        return self.options.scheme == "trapezoid"

    @property
    def energy_weights(self) -> tuple[float, float]:
        """Weights of a step's start and end power in its energy."""
        return (0.5, 0.5) if self.trapezoid else (1.0, 0.0)

    def rc_coefficients(self, h: float) -> tuple[float, float, float]:
        """RC decay over a step of ``h`` and the weights of the start/end currents in V_rc's update."""
        decay = float(bat.rc_decay(self.r1_ohm, self.c1_f, h)) if self.rc_on else 0.0
        if not self.trapezoid:
            return decay, 1.0 - decay, 0.0
        # V_rc after a step whose current goes linearly from I_a to I_b (exact solution of
        # dV/dt = (R1 I - V) / tau): a V + R1 (c_start I_a + c_end I_b), tau = R1 C1.
        lag = self.tau_rc_s * (1.0 - decay) / h
        return decay, lag - decay, 1.0 - lag

    def rc_substep_coefficients(self, dt):
        """:meth:`rc_coefficients` of the trapezoid for an array of sub-step lengths, and R1."""
        dt = np.asarray(dt, dtype=float)
        if not self.rc_on or self.tau_rc_s <= 0:
            z = np.zeros_like(dt)
            return z, z, z, 0.0
        decay = np.exp(-dt / self.tau_rc_s)
        with np.errstate(divide="ignore", invalid="ignore"):
            lag = np.where(dt > 0, self.tau_rc_s * (1.0 - decay) / dt, 1.0)
        return decay, lag - decay, 1.0 - lag, self.r1_ohm


@dataclass(slots=True)
class BlockClock:
    """Where the next block starts: its time, step length, first step index and the steps to the horizon."""

    t0_s: float
    h_s: float
    k0: int
    n_left: int

    @classmethod
    def start(cls, dt_s: float, max_s: float) -> "BlockClock":
        return cls(0.0, dt_s, 0, int(math.ceil(max_s / dt_s)))  # steps of dt_s to the horizon

    def advance(self, kb: int, options: BlockOptions) -> None:
        self.k0 += kb
        self.t0_s += kb * self.h_s
        # Later blocks hold the members that fly longest (the band's far side): longer steps.
        growth, max_s = options.block_growth, options.max_s
        self.n_left = (int(math.ceil((max_s - self.t0_s) / (self.h_s * growth) - STEPS_LEFT_ROUNDING))
                       if self.t0_s < max_s else 0)
        self.h_s *= growth


@dataclass(frozen=True)
class Block:
    """One block's grid, demand and start state for the members still flying (``live``), (n_live, kb)
    arrays, and the buffers of the state at the kb + 1 edges of its steps (edge k: the start of step k,
    edge k + 1 its end)."""

    live: np.ndarray
    #: The demand of the live members.
    demand: PiecewiseDemand
    kb: int
    h_s: float
    t_k: np.ndarray
    rc_decay: float
    c_start: float
    c_end: float
    power_w: np.ndarray
    #: The peak checked at each step's start and (trapezoid) just before its end.
    check_w: np.ndarray
    check_end_w: np.ndarray | None
    soc0: np.ndarray
    v_rc0_v: np.ndarray
    r0_ohm: np.ndarray
    capacity_ah: np.ndarray
    cutoff_v: np.ndarray
    #: The RC recurrence by a scaled cumulative sum (else a filter), with its scale factors.
    rc_scaled: bool
    rc_up: np.ndarray | None
    rc_down: np.ndarray | None
    #: (start, end) edge of every step, to read the edges' EMF as (B, 2, kb) in one indexing.
    pair: np.ndarray
    soc_e: np.ndarray
    v_rc_e_v: np.ndarray
    #: With a :class:`PackThermal`: the temperature and R0 at the edges (buffers, (n_live, kb + 1)) and the
    #: temperature's step coefficients (decay, K per J); None without (R0 is ``r0_ohm`` throughout).
    temp_e_c: np.ndarray | None = None
    r0_e_ohm: np.ndarray | None = None
    temp_decay: float = 1.0
    temp_gain_k_j: float = 0.0

    @property
    def n_live(self) -> int:
        return self.live.size


def open_block(model: BlockModel, ms: MemberState, live: np.ndarray, clock: BlockClock) -> Block:
    """The next block of steps for the members ``live``, from their state in ``ms``."""
    h, trap = clock.h_s, model.trapezoid
    kb = min(model.options.block_steps, clock.n_left)
    t_k = clock.t0_s + np.arange(kb) * h
    decay, c_start, c_end = model.rc_coefficients(h)
    demand = model.demand.rows(live)
    if trap:
        # The demand averaged over each step (a leg may end inside it): the energy of the
        # piecewise-constant demand is then exact, which second order needs. The cutoff is
        # checked at every step's start and end under the peak of the leg in force there.
        p, p_chk, p_chk_end = step_power(demand.breaks_s, demand.power_w, demand.peak_w, t_k, h)
    else:
        p, p_chk = leg_power(demand, t_k)
        p_chk_end = None
    vrc0 = ms.v_rc_v[live, None]
    n_live = live.size
    # The RC recurrence V' = d V + R1 u along the block in closed form,
    # V_k = d^k (V_0 + R1 sum_{j<k} d^-(j+1) u_j): a cumulative sum instead of a filter call. The
    # scaled terms grow as d^-k = exp(k h / tau); beyond RC_SCALED_MAX_EXPONENT (they would
    # approach the float range) the filter runs instead. Both are exact; they differ by rounding.
    tau = model.tau_rc_s
    rc_scaled = model.rc_on and tau > 0 and kb * h / tau <= RC_SCALED_MAX_EXPONENT
    rc_up = rc_down = None
    if rc_scaled:
        ramp = np.arange(1, kb + 1) * (h / tau)
        rc_up, rc_down = model.r1_ohm * np.exp(ramp), np.exp(-ramp)
    # A step's end state is the next step's start state, so one OCV lookup and one current solve
    # per edge serve both the start and the end currents of the trapezoid.
    soc_e = np.empty((n_live, kb + 1))
    vrc_e = np.empty((n_live, kb + 1))
    vrc_e[:, :1] = vrc0
    pair = (np.arange(kb)[None, :] + np.arange(2)[:, None]) if trap else np.arange(kb)[None, :]
    pack = model.pack
    blk = Block(live, demand, kb, h, t_k, decay, c_start, c_end, p, p_chk, p_chk_end, ms.soc[live, None], vrc0,
                pack.r0_ohm[live, None], pack.capacity_ah[live, None], pack.cutoff_v[live, None],
                rc_scaled, rc_up, rc_down, pair, soc_e, vrc_e)
    return blk if model.thermal is None else _with_thermal(model, blk, ms)


def _with_thermal(model: BlockModel, blk: Block, ms: MemberState) -> Block:
    """``blk`` with its temperature and R0 buffers, every edge at the block's start state."""
    th = model.thermal
    temp0 = ms.temperature_c[blk.live, None]
    temp_e = np.repeat(temp0, blk.kb + 1, axis=1)
    r0_e = blk.r0_ohm * th.r0_factor(np.repeat(blk.soc0, blk.kb + 1, axis=1), temp_e)
    decay, gain = th.step_coefficients(blk.h_s)
    return dataclasses.replace(blk, temp_e_c=temp_e, r0_e_ohm=r0_e, temp_decay=decay, temp_gain_k_j=gain)


def _thermal_edges(model: BlockModel, blk: Block, i_ab: np.ndarray) -> None:
    """The temperature at the edges from the heat of each step (``battery.pack_heat_w`` = I (V_rc + R0 I) at
    its start and, for the trapezoid, end: their mean), then R0 there (into the block's buffers). The heat
    is taken with the R0 of the previous iteration: the fixed point converges on both."""
    vrc_e, r0_e, temp_e = blk.v_rc_e_v, blk.r0_e_ohm, blk.temp_e_c
    i_a = i_ab[:, 0]
    q = i_a * (vrc_e[:, :-1] + r0_e[:, :-1] * i_a)
    if model.trapezoid:
        i_b = i_ab[:, 1]
        q = 0.5 * (q + i_b * (vrc_e[:, 1:] + r0_e[:, 1:] * i_b))
    th = model.thermal
    if blk.temp_gain_k_j != 0.0:
        y0 = temp_e[:, :1] - th.ambient_c
        temp_e[:, 1:] = th.ambient_c + lfilter([blk.temp_gain_k_j], [1.0, -blk.temp_decay], q, axis=1,
                                               zi=blk.temp_decay * y0)[0]
    r0_e[:] = blk.r0_ohm * th.r0_factor(blk.soc_e, temp_e)


def _edges_from(model: BlockModel, blk: Block, i_ab: np.ndarray) -> np.ndarray:
    """Charge per step, and the state at the edges (into the block's buffers), from the currents at
    the steps' starts (``i_ab[:, 0]``) and, for the trapezoid, ends (``i_ab[:, 1]``)."""
    h = blk.h_s
    if model.trapezoid:
        i_a, i_b = i_ab[:, 0], i_ab[:, 1]
        dq = (i_a + i_b) * (0.5 * h / S_PER_H)
        u = blk.c_start * i_a + blk.c_end * i_b
    else:
        i_a = i_ab[:, 0]
        dq = i_a * (h / S_PER_H)
        u = blk.c_start * i_a
    soc_e, vrc_e = blk.soc_e, blk.v_rc_e_v
    soc_e[:, 0] = 0.0
    np.cumsum(dq, axis=1, out=soc_e[:, 1:])
    np.subtract(blk.soc0, soc_e / blk.capacity_ah, out=soc_e)
    if blk.rc_scaled:
        np.cumsum(u * blk.rc_up, axis=1, out=vrc_e[:, 1:])
        vrc_e[:, 1:] += blk.v_rc0_v
        vrc_e[:, 1:] *= blk.rc_down
    elif model.rc_on:
        vrc_e[:, 1:] = lfilter([model.r1_ohm], [1.0, -blk.rc_decay], u, axis=1, zi=blk.rc_decay * blk.v_rc0_v)[0]
    else:
        vrc_e[:, 1:] = 0.0
    return dq


def _first_currents(model: BlockModel, blk: Block, first: bool) -> np.ndarray:
    """The iteration's start: every step at the block's initial state (only the iteration count depends
    on it), or demand / the guessed voltage in the run's first block; (n_live, 1 or 2, kb)."""
    p = blk.power_w
    cur = current_for_power_a(bat.ocv_v(model.params, blk.soc0) - blk.v_rc0_v, blk.r0_ohm, p)
    guess = model.options.voltage_guess_v
    if first and guess is not None:
        g = np.asarray(guess, dtype=float)
        if g.ndim == 2 and g.shape[0] == model.demand.n_members:
            g = g[blk.live, :blk.kb]
            w = g.shape[1]
            ok = np.isfinite(g) & (g > 0)
            cur[:, :w] = np.where(ok, p[:, :w] / np.where(ok, g, 1.0), cur[:, :w])
    # A step's end current starts from the next step's start current: the same state, so
    # about the same voltage, under this step's demand (they differ at a leg change).
    i_ab = np.empty((blk.n_live, blk.pair.shape[0], blk.kb))
    i_ab[:, 0] = cur
    if model.trapezoid:
        nxt = cur[:, 1:] * (p[:, :-1] / p[:, 1:])
        i_ab[:, 1, :-1] = np.where(np.isfinite(nxt), nxt, cur[:, :-1])
        i_ab[:, 1, -1] = cur[:, -1]
    return i_ab


def _fixed_point_currents(model: BlockModel, blk: Block, i_ab: np.ndarray) -> np.ndarray:
    """Iterate state from currents and currents from state until no current before a member's end moves."""
    p_pair = blk.power_w[:, None, :]
    thermal = blk.r0_e_ohm is not None
    four_r0p = 4.0 * blk.r0_ohm[:, :, None] * p_pair  # 4 R0 P made once per block (R0 constant)
    r0_start = blk.r0_ohm
    rtol = model.options.current_rtol
    for _it in range(max(BLOCK_MAX_ITERS, blk.kb + 1)):
        _edges_from(model, blk, i_ab)
        if thermal:
            _thermal_edges(model, blk, i_ab)
            four_r0p = 4.0 * blk.r0_e_ohm[:, blk.pair] * p_pair
            r0_start = blk.r0_e_ohm[:, :-1]
        emf = (bat.ocv_v(model.params, blk.soc_e) - blk.v_rc_e_v)[:, blk.pair]
        # battery.root_current_a on (B, 2, kb), the block's demand at both edges.
        new = bat.root_current_a(emf, emf * emf - four_r0p, p_pair)
        moved = (np.abs(new - i_ab) > rtol * np.abs(new) + BLOCK_CURRENT_ATOL_A).any(axis=1)
        # Only steps before a member's end matter: those before its terminal voltage at the
        # mean demand first falls to the cutoff (the peak check ends it there or earlier; a
        # NaN demand ends it too). Their state depends only on earlier steps, so once those
        # are converged the end is found exactly; what comes after never feeds back.
        before_end = np.logical_and.accumulate(emf[:, 0] - r0_start * new[:, 0] > blk.cutoff_v, axis=1)
        i_ab = new
        if not (moved & before_end).any():
            break
    return i_ab


def _cumsum_before(a: np.ndarray) -> np.ndarray:
    """Sum of the steps before each step, along axis 1 (a step's own NaN does not reach its start)."""
    out = np.zeros_like(a)
    np.cumsum(a[:, :-1], axis=1, out=out[:, 1:])
    return out


@dataclass(frozen=True)
class BlockSolution:
    """The converged block, (n_live, kb) per step: the state at its start (``_k``) and end (``_after``),
    the charge and energy drawn in it and before it, and the voltages of the end checks."""

    dq_ah: np.ndarray
    de_wh: np.ndarray
    soc_k: np.ndarray
    v_rc_k_v: np.ndarray
    soc_after: np.ndarray
    v_rc_after_v: np.ndarray
    q_k_ah: np.ndarray
    e_k_wh: np.ndarray
    #: Terminal voltage at each step's start under the mean demand.
    voltage_v: np.ndarray
    #: The voltage (and feasibility) checked at the step's start: under the peak if one is given.
    check_v: np.ndarray
    check_feasible: np.ndarray
    #: Trapezoid: the voltage (and feasibility) just before the step's end under the peak there.
    end_check_v: np.ndarray | None
    end_check_feasible: np.ndarray | None
    #: R0 at each step's start (the crossings inside a step hold it), and the temperature at the block's
    #: end (NaN without a :class:`PackThermal`).
    r0_k_ohm: np.ndarray
    temp_end_c: np.ndarray
    #: R0 at each step's end where it varies (None: constant).
    r0_after_ohm: np.ndarray | None = None


def solve_block(model: BlockModel, blk: Block, ms: MemberState, first: bool) -> BlockSolution:
    """The block's currents at their fixed point, and every voltage the events need from one solve:
    (start, mean demand), (end, mean demand), (start, peak at the start), (end, peak before the end).
    ``first``: the run's first block (the voltage guess applies)."""
    i_ab = _fixed_point_currents(model, blk, _first_currents(model, blk, first))
    dq = _edges_from(model, blk, i_ab)
    if blk.r0_e_ohm is not None:
        _thermal_edges(model, blk, i_ab)
    soc_e, vrc_e = blk.soc_e, blk.v_rc_e_v
    emf_e = bat.ocv_v(model.params, soc_e) - vrc_e
    n_live, kb, pair, p = blk.n_live, blk.kb, blk.pair, blk.power_w
    idx = np.concatenate([pair, pair])
    if model.trapezoid:
        demand = np.concatenate([p, p, blk.check_w, blk.check_end_w], axis=1).reshape(n_live, 4, kb)
    else:
        demand = np.concatenate([p, blk.check_w], axis=1).reshape(n_live, 2, kb)
    r0_idx = blk.r0_ohm[:, :, None] if blk.r0_e_ohm is None else blk.r0_e_ohm[:, idx]
    cur_all, volt_all, feas_all = bat.solve_current(emf_e[:, idx], 0.0, r0_idx, demand)
    half = pair.shape[0]
    cur, volt, feas = cur_all[:, 0], volt_all[:, 0], feas_all[:, 0]
    v_end = feas_end = None
    if model.trapezoid:
        end, volt_end = cur_all[:, 1], volt_all[:, 1]
        v_end, feas_end = volt_all[:, 3], feas_all[:, 3]
    if not model.demand.has_peak:
        v_chk, feas_chk = volt, feas
    else:
        v_chk, feas_chk = volt_all[:, half], feas_all[:, half] & feas
    w_start, w_end = model.energy_weights
    de = (w_start * volt * cur + (w_end * volt_end * end if model.trapezoid else 0.0)) * (blk.h_s / S_PER_H)
    q_k = ms.charge_ah[blk.live, None] + _cumsum_before(dq)
    e_k = ms.energy_wh[blk.live, None] + _cumsum_before(de)
    if blk.r0_e_ohm is None:
        r0_k, r0_after, temp_end = np.broadcast_to(blk.r0_ohm, (n_live, kb)), None, np.full(n_live, np.nan)
    else:
        r0_k, r0_after, temp_end = blk.r0_e_ohm[:, :-1], blk.r0_e_ohm[:, 1:], blk.temp_e_c[:, -1].copy()
    return BlockSolution(dq, de, soc_e[:, :-1], vrc_e[:, :-1], soc_e[:, 1:], vrc_e[:, 1:], q_k, e_k,
                         volt, v_chk, feas_chk, v_end, feas_end, r0_k, temp_end, r0_after)
