"""Battery EKF on an aged, half-charged pack it is told nothing about (configured = nameplate).

Truth: synthetic flights of tests/support/synthetic.py (the core equivalent circuit with a truth pack, noisy samples).
The aged pack is the usual end-of-life definition, 80 % of rated capacity and twice the internal
resistance; it starts at 50 % SoC, where the LiPo OCV curve is flattest (docs/reference.md / the profile's OCV table:
3.73-3.82 V/cell over 20-50 %), so the capacity is learned from the coulomb count slowly.
"""
from __future__ import annotations

import numpy as np
import pytest

from powersvc.estimation.battery_ekf import CAPACITY_CONFIGURED_REL_SIGMA, Q, SOC, BatteryEKF
from support.synthetic import flight_profile, run_ekf, synth_flight

#: End-of-life pack: 80 % of rated capacity, 2x rated internal resistance (the usual EoL criteria).
EOL_CAPACITY_FACTOR = 0.8
EOL_R0_FACTOR = 2.0
START_SOC = 0.5
DT_S = 0.1  # synth_flight's sample period


def _drawn_ah(flight) -> np.ndarray:
    return np.cumsum(flight.current_a) * DT_S / 3600.0


@pytest.mark.parametrize("pattern, seed", [("hover", 1), ("mixed", 1)])
def test_aged_pack_capacity_nearer_truth_than_nameplate_by_half_charge(pattern, seed):
    """By the time half of the pack's usable charge is drawn, the data must outweigh the prior: the
    capacity estimate is nearer the truth than the nameplate. With the former 10 % prior (end of life at
    2 sigma) it was still nearer the nameplate (hover: 1.40 Ah of truth 1.20, nameplate 1.50), and the
    predicted time remaining ~20 % long."""
    b = flight_profile().battery
    q_true = EOL_CAPACITY_FACTOR * b.capacity_ah
    f = synth_flight(pattern=pattern, capacity_ah=q_true, r0_ohm=EOL_R0_FACTOR * b.r0_ohm, start_soc=START_SOC,
                     seed=seed, duration_s=900.0)
    ekf = BatteryEKF(b, capacity_configured=True)
    hist = run_ekf(f, ekf)
    x = np.array([h[1] for h in hist])
    drawn = _drawn_ah(f)
    k = int(np.searchsorted(drawn, 0.5 * drawn[-1]))
    q_half = x[k, Q]
    assert abs(q_half - q_true) < abs(q_half - b.capacity_ah)
    # The truth stays inside the filter's 3-sigma band all the way (a wider prior must not make it overconfident).
    P = np.array([h[2] for h in hist])
    z = np.abs(x[:, Q] - q_true) / np.sqrt(P[:, Q, Q])
    assert np.all(z < 3.0)


def test_aged_pack_remaining_charge_at_half_charge():
    """What the prediction uses is the remaining charge SoC x Q. At half the usable charge drawn it is
    within half of the nameplate's miss (the nameplate with the true SoC would overstate it by 25 %)."""
    b = flight_profile().battery
    q_true = EOL_CAPACITY_FACTOR * b.capacity_ah
    f = synth_flight(pattern="hover", capacity_ah=q_true, r0_ohm=EOL_R0_FACTOR * b.r0_ohm, start_soc=START_SOC,
                     seed=3, duration_s=900.0)
    ekf = BatteryEKF(b, capacity_configured=True)
    x = np.array([h[1] for h in run_ekf(f, ekf)])
    drawn = _drawn_ah(f)
    k = int(np.searchsorted(drawn, 0.5 * drawn[-1]))
    rel = x[k, SOC] * x[k, Q] / (f.soc[k] * q_true) - 1.0
    nameplate_miss = b.capacity_ah / q_true - 1.0
    assert abs(rel) < 0.5 * nameplate_miss


def test_new_half_charged_pack_capacity_stays_near_nameplate():
    """The other side of a wider prior: a new pack (truth = nameplate) on the same flat part of the OCV
    curve must not wander: after the first minute the estimate stays within half a prior sigma."""
    b = flight_profile().battery
    f = synth_flight(pattern="hover", start_soc=START_SOC, seed=1, duration_s=900.0)
    ekf = BatteryEKF(b, capacity_configured=True)
    hist = run_ekf(f, ekf)
    t = np.array([h[0] for h in hist])
    x = np.array([h[1] for h in hist])
    after = t > 60.0
    assert np.max(np.abs(x[after, Q] / b.capacity_ah - 1.0)) < 0.5 * CAPACITY_CONFIGURED_REL_SIGMA
