"""The overlay in a real browser: powersim -> `powersvc run` -> `powersvc overlay` -> headless Chromium.

Asserts what a person sees on the page: the vehicle's card, a time left (m:ss) that goes down as the vehicle
hovers, its 5-95 % band, the warning state of a flight forced short (a tiny pack far from home), and the
stale state once the simulator stops. Without a browser the test skips on a developer's machine and fails
in CI (CI=true): `make test` installs Debian's chromium first.
"""
from __future__ import annotations

import os
import re
import time
from pathlib import Path

import pytest

from support import network
from powersvc.overlay.headless import BrowserMissing, browser_available, chromium_page
from support.overlay_stack import start_stack, tiny_pack_profile

HERE = Path(__file__).resolve().parent
#: A displayed duration: m:ss or h:mm:ss (the page's format, docs/overlay.md).
DURATION = re.compile(r"^(\d+:)?\d{1,2}:\d{2}$")
#: Generous bounds: a loaded machine (a shared 2-core box, a busy CI runner) starts Python processes slowly; on
#: an idle one each wait below ends within seconds.
WAIT_S = 60.0
PAGE_WAIT_S = 60.0
#: Vehicle time (s) by which hover.toml's takeoff to 10 m is over.
HOVERING_AFTER_T_S = 20.0
#: Vehicle time over which the hover's time left must fall, s.
FALLS_OVER_S = 30.0


@pytest.fixture(scope="module")
def page():
    try:
        browser_available()
    except BrowserMissing as exc:
        # `make test` (the README's test command, which CI runs) and CI require the browser: a skip there would
        # hide that the page was never seen
        if os.environ.get("CI", "").lower() == "true" or os.environ.get("POWERSVC_REQUIRE_BROWSER") == "1":
            pytest.fail(f"the browser test needs a browser here: {exc}")
        pytest.skip(str(exc))
    with chromium_page() as pg:
        yield pg


def _seconds(text: str) -> float:
    parts = [int(p) for p in text.replace("\u2212", "-").split(":")]
    s = 0
    for p in parts:
        s = s * 60 + p
    return float(s)


def card_state(page) -> dict | None:
    """What the first card shows (visible text, and the level attribute the colours follow)."""
    return page.evaluate("""() => {
        const c = document.querySelector('.card');
        if (!c) return null;
        const t = (r) => { const e = c.querySelector(`[data-role="${r}"]`); return e ? e.innerText.trim() : null; };
        return {vehicle: c.querySelector('.vid').innerText, level: c.dataset.level, headline: c.dataset.headline,
                status: t('status'), time_left: t('time-left'), band: t('band'), ret: t('return'),
                return_state: c.querySelector('[data-role="return"]').dataset.state, alerts: t('alerts'),
                foot: t('foot'), soc: t('soc'), visible: c.offsetParent !== null,
                t_s: c.dataset.tS === '' ? null : Number(c.dataset.tS)};
    }""")


def wait_card(page, cond, timeout_s: float = WAIT_S) -> dict:
    last = [None]

    def check():
        last[0] = card_state(page)
        return last[0] is not None and cond(last[0])

    assert network.wait_for(check, timeout_s, 0.25), f"page never showed it; last card: {last[0]}"
    return last[0]


@pytest.fixture()
def stack_for(tmp_path):
    stacks = []

    def make(scenario: Path, profile: str = "generic-1500"):
        st = start_stack(tmp_path, scenario, profile=profile)
        stacks.append(st)
        return st

    yield make
    for st in stacks:
        st.close()


def test_card_time_left_decreases_with_band_then_stale(page, stack_for):
    st = stack_for(HERE / "hover.toml")
    assert network.wait_for(lambda: _loads(page, st.url), PAGE_WAIT_S, 0.5), st.logs()
    # past the takeoff (10 m at the simulator's climb rate: well within 20 s), hovering
    # ... and with the headline a pilot acts on (keep flying: `recent`, once the mix is known)
    first = wait_card(page, lambda c: (c["t_s"] or 0) > HOVERING_AFTER_T_S and c["headline"] == "recent"
                      and DURATION.match(c["time_left"] or ""))
    assert first["visible"] and first["vehicle"] == "Vehicle 1"
    # early in the flight the battery filter may still be learning: said in words, not hidden
    assert (first["level"], first["status"]) == ("ok", "OK") or (
        first["level"] == "caution" and first["status"].startswith("NOT CONVERGED")), first
    # the band: "lo – hi (5–95 %)" around the big number
    lo, hi = re.match(r"^(\S+) \u2013 (\S+) \(5\u201395 %\)$", first["band"]).groups()
    assert _seconds(lo) <= _seconds(first["time_left"]) <= _seconds(hi), first
    # the same headline scenario 30 s of flight later (vehicle time, so a slow machine only waits longer): a
    # hover's time left falls by about that much, far more than a filter's correction moves it
    later = wait_card(page, lambda c: (c["t_s"] or 0) > first["t_s"] + FALLS_OVER_S
                      and c["headline"] == first["headline"] and DURATION.match(c["time_left"] or ""))
    assert _seconds(later["time_left"]) < _seconds(first["time_left"]), (first, later)
    # the simulator stops: the card says STALE with the reason, the number struck through (not 0, not gone)
    st.stop("sim")
    stale = wait_card(page, lambda c: c["level"] == "stale", timeout_s=WAIT_S)
    assert stale["status"] == "STALE" and "telemetry stopped" in stale["foot"], stale
    assert DURATION.match(stale["time_left"]), stale  # the last figure, marked stale, never blanked to 0
    assert page.evaluate("getComputedStyle(document.querySelector('.big')).textDecorationLine") == "line-through"


def test_tiny_pack_far_out_shows_the_warning_state(page, stack_for, tmp_path):
    profile = tiny_pack_profile(tmp_path)
    st = stack_for(HERE / "tiny_pack.toml", profile=str(profile))
    assert network.wait_for(lambda: _loads(page, st.url), PAGE_WAIT_S, 0.5), st.logs()
    warn = wait_card(page, lambda c: c["level"] in ("warning", "danger"), timeout_s=90.0)
    # what the pilot reads: a return that is at risk or impossible, or a low battery, in words
    assert warn["status"] != "OK" and re.search(r"RETURN|BATTERY", warn["status"] + " " + warn["ret"]), warn
    colour = page.evaluate("getComputedStyle(document.querySelector('.card .status')).backgroundColor")
    assert colour in ("rgb(255, 179, 0)", "rgb(192, 0, 0)"), colour  # the warning amber / danger red


def _loads(page, url: str) -> bool:
    try:
        page.goto(url, timeout=3000)
    except Exception:  # noqa: BLE001 - the overlay is still starting: try again (playwright's own error type)
        return False
    return page.locator("#connection").get_attribute("data-state") in ("open", "connecting")
