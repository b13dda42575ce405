"""``powersvc overlay``: the ground-station page, fed from Zenoh (docs/overlay.md).

Zenoh flags are the other commands' (``-m/-e/-l/-c``, ``--no-multicast-scouting``): behind the ground
router, ``-e tcp/<router>:7447``; with TLS and access control, ``-c`` the ground's client config
(deploy/README.md).
"""
from __future__ import annotations

import argparse
import signal
import sys
import threading
import time

from powersvc.argtypes import port_number, pos_float
from powersvc.cli import UsageError
from powersvc.cli_service import add_zenoh_flags, zenoh_options_from_args

__all__ = ["cmd_overlay", "configure"]


def cmd_overlay(args) -> int:
    from powersvc.adapters.zenoh_out import ZenohOutputError
    from powersvc.overlay.run import start_overlay
    from powersvc.overlay.server import OverlayServerError

    opts = zenoh_options_from_args(args)
    try:
        overlay = start_overlay(opts, bind=args.bind, port=args.port, stale_after_s=args.stale_after_s)
    except (OverlayServerError, ZenohOutputError) as exc:
        raise UsageError(str(exc)) from exc
    print(f"overlay: {overlay.url} (Ctrl-C stops)", flush=True)
    stop = threading.Event()
    old = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        t_end = None if args.duration is None else time.monotonic() + args.duration
        while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
            stop.wait(0.2)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        overlay.close()
    return 0


def configure(name: str, p: argparse.ArgumentParser) -> None:
    """powersvc.cli entry point."""
    from powersvc.overlay.run import DEFAULT_BIND, DEFAULT_PORT
    from powersvc.overlay.view import OVERLAY_STALE_AFTER_S

    p.add_argument("--port", type=port_number, default=DEFAULT_PORT, metavar="PORT",
                   help=f"HTTP port of the page (default {DEFAULT_PORT}; 0: a free one, printed)")
    p.add_argument("--bind", default=DEFAULT_BIND, metavar="ADDRESS",
                   help=f"address to serve on (default {DEFAULT_BIND}, this machine only; 0.0.0.0 for a tablet "
                        "on the network: anyone who reaches it sees the fleet)")
    p.add_argument("--stale-after-s", type=pos_float, default=OVERLAY_STALE_AFTER_S, metavar="S",
                   help=f"no record for S seconds and the page says stale itself (default {OVERLAY_STALE_AFTER_S:g}: "
                        "ten periods of the service's default 2 Hz)")
    p.add_argument("--duration", type=pos_float, default=None, metavar="S", help="stop after S seconds")
    add_zenoh_flags(p)
    p.set_defaults(func=cmd_overlay)

    def one_line_error(message: str):  # bad usage: one clear line on stderr, exit 2
        sys.stderr.write(f"{p.prog}: error: {message} (see {p.prog} --help)\n")
        sys.exit(2)

    p.error = one_line_error
