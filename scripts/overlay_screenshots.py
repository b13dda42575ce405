"""Screenshots of the overlay page for docs/overlay/ (normal.png, warning.png), from real flights.

    .venv/bin/python scripts/overlay_screenshots.py [--out docs/overlay]

The flights are the browser test's (tests/overlay: hover.toml, and tiny_pack.toml on a 0.6 Ah pack), flown
by powersim at 5x real time into `powersvc run` and `powersvc overlay` on loopback (tests/support/
overlay_stack.py); the page is shot in Debian's headless Chromium (powersvc/overlay/headless.py) once it
shows the state: a converged `recent` figure with a minute of history, and a warning or danger state.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "tests")]

from powersvc.overlay.headless import chromium_page  # noqa: E402
from support.overlay_stack import start_stack, tiny_pack_profile  # noqa: E402

#: Enough strip chart to see the countdown against the ideal line (s of vehicle time).
NORMAL_AFTER_T_S = 120.0
WAIT_S = 120.0
CARD_STATE = "() => { const c = document.querySelector('.card'); return c ? [c.dataset.level, c.dataset.headline, " \
             "Number(c.dataset.tS || 0)] : null; }"


def _shoot(page, url: str, ready, out: Path) -> None:
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        try:
            page.goto(url, timeout=3000)
            break
        except Exception:  # noqa: BLE001 - the overlay is still starting (playwright's error type)
            time.sleep(0.5)
    while time.monotonic() < deadline:
        state = page.evaluate(CARD_STATE)
        if state and ready(*state):
            page.wait_for_timeout(1200)  # one more update and tick drawn
            page.locator(".card").first.screenshot(path=str(out))
            print(f"wrote {out} ({state[0]}, t = {state[2]:.0f} s)")
            return
        time.sleep(0.25)
    raise SystemExit(f"the page never reached the state for {out.name}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=REPO / "docs" / "overlay")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    flights = REPO / "tests" / "overlay"
    with tempfile.TemporaryDirectory() as tmp, chromium_page(width=760, height=1100) as page:
        tmp = Path(tmp)
        st = start_stack(tmp, flights / "hover.toml")
        try:
            _shoot(page, st.url, lambda level, head, t: level == "ok" and head == "recent" and t > NORMAL_AFTER_T_S,
                   args.out / "normal.png")
        finally:
            st.close()
        st = start_stack(tmp, flights / "tiny_pack.toml", profile=str(tiny_pack_profile(tmp)))
        try:
            _shoot(page, st.url, lambda level, head, t: level in ("danger", "warning") and t > 30.0,
                   args.out / "warning.png")
        finally:
            st.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
