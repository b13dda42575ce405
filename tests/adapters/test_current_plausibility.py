"""The current-channel check of the log readers counts the pack's cells from the chemistry's full cell voltage
(powersvc/adapters/logs/plausibility.py): a full 6S LiHV pack (4.35 V/cell: 26.1 V) is 6 cells, not 7."""
from __future__ import annotations

import numpy as np

from powersvc.adapters.logs.plausibility import cell_full_v, check_current_plausibility


def _log(v_start: float, v_end: float, flown_a: float) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """60 s at rest, 600 s flown at ``flown_a``, 60 s at rest; the voltage falls linearly while flown."""
    t = np.arange(0.0, 720.0, 1.0)
    air = (t >= 60.0) & (t < 660.0)
    v = np.where(t < 60.0, v_start, np.where(air, v_start + (v_end - v_start) * (t - 60.0) / 600.0, v_end))
    cols = {"voltage_v": v, "current_a": np.where(air, flown_a, 0.0), "in_air": air.astype(float)}
    return t, cols


def test_full_lihv_pack_is_six_cells():
    # 26.0 V full (4.33 V/cell) to 22.2 V at rest after landing (3.70 V/cell): 18 A for 600 s = 3.0 Ah.
    assert cell_full_v("lihv") == 4.35 and cell_full_v("lipo") == 4.2
    t, cols = _log(26.0, 22.2, 18.0)
    lihv = check_current_plausibility(t, cols, 4.0, "lihv.ulg", chemistry="lihv")
    assert any("(6S, 4000 mAh pack)" in n for n in lihv.notes), lihv.notes
    # Taken as LiPo (4.2 V/cell), the same pack reads as 7 cells.
    t, cols = _log(26.0, 22.2, 18.0)
    lipo = check_current_plausibility(t, cols, 4.0, "lihv.ulg")
    assert any("(7S," in n for n in lipo.notes), lipo.notes


def test_a_lipo_pack_still_counts_as_before_and_a_low_channel_is_flagged():
    # 6S LiPo 25.2 -> 22.2 V: 6 cells; the drop needs >= (0.5 - 0.05) / 1.2 x 4 Ah = 1.5 Ah, a channel
    # counting 0.5 Ah (3 A for 600 s) is below half of that and made unknown.
    t, cols = _log(25.2, 22.2, 3.0)
    found = check_current_plausibility(t, cols, 4.0, "lipo.bin", chemistry="lipo")
    assert "current_a" in found.lacks and "(6S, 4000 mAh pack) needs >= 1500 mAh" in found.lacks["current_a"]
    assert np.all(np.isnan(cols["current_a"]))


def test_the_log_s_cell_count_wins():
    t, cols = _log(26.0, 22.2, 18.0)
    found = check_current_plausibility(t, cols, 4.0, "px4.ulg", cells=6)
    assert any("(6S," in n for n in found.notes)
