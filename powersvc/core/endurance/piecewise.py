"""The block solver: :func:`simulate_to_cutoff` for a batch of piecewise-constant demands, a block of
steps at once (docs/physics.md §6)."""
from __future__ import annotations

import math

import numpy as np

from .. import battery as bat
from ..effects import EffectConfig
from ..profile import BatteryParams
from .block import BlockClock, BlockModel, BlockOptions, open_block, solve_block
from .demand import PiecewiseDemand
from .events import carry_on, end_members_trapezoid, end_members_zoh, find_events
from .result import MAX_TIME, EnduranceResult, reason_names
from .state import MemberState
from .stepwise import check_step_s
from .thermal import PackThermal

__all__ = ["simulate_piecewise_to_cutoff", "solve_piecewise"]


def simulate_piecewise_to_cutoff(
    params: BatteryParams,
    breaks_s: np.ndarray,
    power_w: np.ndarray,
    dt_s: float,
    *,
    peak_power_w: np.ndarray | None = None,
    state: bat.BatteryState | None = None,
    effects: EffectConfig | None = None,
    options: BlockOptions = BlockOptions(),
) -> EnduranceResult:
    """:func:`simulate_to_cutoff` for a batch of piecewise-constant demands, solved a block of steps at once.
    (:func:`solve_piecewise` takes the same on a typed demand, and a :class:`~.thermal.PackThermal`.)

    ``options``: how it solves, a :class:`BlockOptions` (``max_s``, ``voltage_guess_v``, ``scheme``,
    ``block_steps``, ``block_growth``, ``current_rtol``; each explained below).

    ``voltage_guess_v`` (B, k): a first guess of the terminal voltage at the first block's steps
    (e.g. the solution of a similar problem, ``block_voltage_v`` of its result), from which the
    first currents are demand / voltage: only the number of iterations depends on it, not the
    result. Missing or non-finite entries start from the current of the initial state. (A voltage,
    not a current: it changes little when the demand of the similar problem differs.)

    ``scheme``: "zoh" holds the current of a step's start over the step (the model of
    :func:`simulate_to_cutoff` and :func:`battery.step`, first order in ``dt``); "trapezoid" draws
    the mean of the currents at the step's start and end (the same demand at both) and integrates
    the RC pair exactly for a current varying linearly over the step: second order, so a few tens of
    steps give what the zero-order hold needs hundreds for. Both converge to the same solution as
    ``dt`` -> 0; the end of the flight is found on the grid of step starts in both.

    ``block_growth`` (trapezoid only): each block's step is this factor longer than the previous
    block's, so members flying far beyond the first block (a band's far side) reach their end or the
    horizon in a few blocks instead of many.

    ``current_rtol``: the fixed-point iteration of a block stops when no current before a member's end
    moves by more than this fraction (default ``BLOCK_CURRENT_RTOL``). The error left is about the
    contraction factor (~0.15) times the last move, so the times carry a far smaller relative error.

    Member ``b`` draws ``power_w[b, j]`` while ``t < breaks_s[b, j]`` (the first such ``j``; pad
    ``breaks_s`` with ``inf``) and ``power_w[b, -1]`` after the last break; ``peak_power_w`` (same
    shape) is the sustained peak checked for the cutoff. ``breaks_s``: (B, L); ``power_w``: (B, L + 1).
    The battery fields of ``params`` and of ``state`` may be scalars or (B,) arrays; the RC pair
    (R1, C1) must be one scalar pair.

    Same discrete model, same step rule, same crossing interpolation and the same results (to
    ``BLOCK_CURRENT_RTOL``) as :func:`simulate_to_cutoff` with the equivalent power function, but
    instead of one numpy step per time step it solves ``block_steps`` steps together: the currents
    of the block are iterated to their fixed point (state along the block from the currents by a
    cumulative sum for the charge and a first-order linear filter for the RC pair, then the
    currents from the state by :func:`battery.solve_current`). Each iteration makes one more step
    exact and shrinks the error of the later ones by the factor
    (fraction of the charge drawn in the block) x (dOCV/dSoC) / (terminal voltage), ~0.2 for a whole
    discharge, so 6-10 iterations reach ``BLOCK_CURRENT_RTOL``.
    """
    return solve_piecewise(params, PiecewiseDemand.of(breaks_s, power_w, peak_power_w), dt_s,
                           state=state, effects=effects, options=options)


def solve_piecewise(params: BatteryParams, demand: PiecewiseDemand, dt_s: float, *,
                    state: bat.BatteryState | None = None, effects: EffectConfig | None = None,
                    options: BlockOptions = BlockOptions(), thermal: PackThermal | None = None) -> EnduranceResult:
    """:func:`simulate_piecewise_to_cutoff` on a validated demand and typed options.

    ``thermal``: the pack's temperature carried along the flight (heated by its losses, cooled to the air) and
    R0(SoC, T) with it (:class:`~.thermal.PackThermal`); None: R0 is ``params``' throughout."""
    check_step_s(dt_s)
    start = bat.initial_state(params) if state is None else state
    model = BlockModel.of(params, demand, effects, options, thermal)
    nb = demand.n_members
    ms = MemberState.at_start(start, model.rc_on, (nb,), thermal.temperature_c if thermal is not None else math.nan)
    live = np.flatnonzero(~ms.end_at_reserve_already(model.pack))
    first_block = np.zeros((nb, 0))
    clock = BlockClock.start(dt_s, options.max_s)
    end_members = end_members_trapezoid if model.trapezoid else end_members_zoh
    # Steps after a member's end (a demand it cannot meet: infinite or NaN currents) feed only later
    # steps of that member, which are discarded: their floating-point warnings mean nothing.
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        while live.size and clock.n_left > 0:
            blk = open_block(model, ms, live, clock)
            first = clock.k0 == 0
            sol = solve_block(model, blk, ms, first)
            if first:
                first_block = np.full((nb, blk.kb), np.nan)
                first_block[live] = sol.voltage_v
            done = end_members(model, blk, sol, find_events(model, blk, sol), ms)
            live = carry_on(blk, sol, ms, done)
            clock.advance(blk.kb, options)
    ms.reason[live] = MAX_TIME
    ms.time_s[live] = clock.t0_s
    return EnduranceResult(time_s=ms.time_s, reason=reason_names(ms.reason), energy_wh=ms.energy_wh,
                           charge_ah=ms.charge_ah,
                           final_state=bat.BatteryState(ms.soc, ms.v_rc_v, ms.charge_ah.copy(), ms.energy_wh.copy()),
                           block_voltage_v=first_block)
