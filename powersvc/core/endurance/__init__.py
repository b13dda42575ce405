"""Flight time from a power demand: the ideal energy bound and the battery-model simulation
(docs/physics.md §6).

* :func:`flight_time_ideal_s` (:mod:`.summary`): usable rated energy / power (seed 001: 22.2 Wh /
  137.46 W = 9.69 min = 581 s). No sag, no cutoff, no reserve effects beyond the reserve charge.
* :func:`simulate_to_cutoff` (:mod:`.stepwise`): the equivalent circuit of :mod:`powersvc.core.battery`
  stepped at the demanded power until the first of the pack's limits is reached (the loaded cell
  voltage, or a reserve of charge, SoC or energy: :mod:`.stop`) or the pack cannot deliver the power;
  one numpy step per time step for the whole batch.
* :func:`simulate_piecewise_to_cutoff` (:mod:`.piecewise`): the same for a batch of piecewise-constant
  demands, a block of steps at once (:mod:`.block`), the ends of the flights placed inside their steps
  (:mod:`.events`, :mod:`.crossing`); the predictor's forward model.

The solvers carry a :class:`~.state.MemberState` per batch member and return an
:class:`~.result.EnduranceResult`.
"""
from __future__ import annotations

from . import block, crossing, demand, events, piecewise, result, state, stepwise, stop, summary, thermal
from .block import (BLOCK_CURRENT_ATOL_A, BLOCK_CURRENT_RTOL, BLOCK_MAX_ITERS, BLOCK_STEPS, RC_SCALED_MAX_EXPONENT,
                    BlockOptions)
from .crossing import CROSSING_ITERS
from .demand import PiecewiseDemand, step_power
from .events import SUBSTEP_ITERS
from .piecewise import simulate_piecewise_to_cutoff, solve_piecewise
from .result import DEFAULT_MAX_S, REASONS, EnduranceResult
from .stepwise import flight_time_to_cutoff_s, simulate_to_cutoff
from .stop import bound_limit, configured_limits, energy_left_wh, soc_at_energy_left
from .summary import EnduranceSummary, endurance, flight_time_ideal_s
from .thermal import PackThermal

__all__ = [
    "DEFAULT_MAX_S", "REASONS", "EnduranceResult", "flight_time_ideal_s", "simulate_to_cutoff",
    "flight_time_to_cutoff_s", "simulate_piecewise_to_cutoff", "solve_piecewise", "BlockOptions",
    "PiecewiseDemand", "step_power", "EnduranceSummary", "endurance", "BLOCK_STEPS", "RC_SCALED_MAX_EXPONENT",
    "BLOCK_CURRENT_RTOL", "BLOCK_CURRENT_ATOL_A", "BLOCK_MAX_ITERS", "CROSSING_ITERS", "SUBSTEP_ITERS",
    "bound_limit", "configured_limits", "energy_left_wh", "soc_at_energy_left",
    "PackThermal",
    "block", "crossing", "demand", "events", "piecewise", "result", "state", "stepwise", "stop", "summary", "thermal",
]
