"""``powersvc`` command line: a thin dispatcher over subcommand modules.

Each subcommand lives in its own module, imported only when that subcommand runs (so
``powersvc power`` does not import MAVLink or Zenoh). To add one, add a line to ``COMMANDS``:

    "name": ("package.module", "one-line help"),

The module provides ``configure(name: str, parser: argparse.ArgumentParser) -> None``, which adds
the arguments and sets ``parser.set_defaults(func=callable)``; ``func(args) -> int`` is the exit
code. Errors of bad input (:class:`UsageError`, ``ProfileError``) are printed as one line on
stderr with exit code 2, without a traceback.
"""
from __future__ import annotations

import argparse
import importlib
import logging
import sys

__all__ = ["COMMANDS", "EXIT_USAGE", "UsageError", "build_parser", "main"]

#: name -> (module, help). One line per subcommand; modules are imported lazily.
COMMANDS: dict[str, tuple[str, str]] = {
    "power": ("powersvc.cli_power", "steady-flight power of a profile with one of the models"),
    "endurance": ("powersvc.cli_power", "flight time: ideal energy bound and battery model to cutoff"),
    "profile": ("powersvc.cli_power", "vehicle profiles: new, show, list"),
    "effects": ("powersvc.cli_power", "the effect catalog with formulas and sources"),
    "calibrate": ("powersvc.cli_discrepancy", "fit the coefficients of the profile's terms to one flight log"),
    "discrepancy": ("powersvc.cli_discrepancy", "locate, name and add the missing effects of a profile from a flight log"),
    "run": ("powersvc.cli_service", "the online service: MAVLink link in, predictions out on Zenoh and MAVLink"),
    "replay": ("powersvc.cli_service", "replay a flight log (.ulg, .bin, .tlog) through the engine, faster than real time"),
    "demo": ("powersvc.cli_service", "simulator on a mission + the service + a live Zenoh subscriber, all on loopback"),
    "listen": ("powersvc.cli_service", "print the records published on Zenoh (powersvc/**)"),
    "overlay": ("powersvc.cli_overlay", "the ground-station page: every vehicle's time left, live from Zenoh, on HTTP"),
}

EXIT_USAGE = 2
log = logging.getLogger("powersvc")


class UsageError(Exception):
    """Bad input from the command line user: reported as one line, exit code 2."""


def _error_types() -> tuple[type[BaseException], ...]:
    from powersvc.core.profile import ProfileError

    return (UsageError, ProfileError)


def _chosen(argv: list[str]) -> str | None:
    # The first token naming a subcommand; top-level options take no values except --log-level.
    skip = False
    for tok in argv:
        if skip:
            skip = False
            continue
        if tok == "--log-level":
            skip = True
            continue
        if not tok.startswith("-"):
            return tok if tok in COMMANDS else None
    return None


def build_parser(argv: list[str]) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="powersvc", description="Physics-based remaining flight time for multirotors.")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging on stderr")
    parser.add_argument("--log-level", default=None, choices=["DEBUG", "INFO", "WARNING", "ERROR"], help="logging level (default WARNING)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    chosen = _chosen(argv)
    for name, (module, help_text) in COMMANDS.items():
        sp = sub.add_parser(name, help=help_text, description=help_text)
        if name == chosen:
            importlib.import_module(module).configure(name, sp)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(argv)
    args = parser.parse_args(argv)  # argparse exits 2 with one usage line on bad arguments
    level = "DEBUG" if args.verbose else (args.log_level or "WARNING")
    logging.basicConfig(level=getattr(logging, level), format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    func = getattr(args, "func", None)
    if func is None:
        parser.print_help(sys.stderr)
        return EXIT_USAGE
    try:
        return int(func(args) or 0)
    except _error_types() as exc:
        msg = " ".join(str(exc).split())  # one line
        print(f"powersvc {args.command}: error: {msg}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        # Output piped into a closed reader (e.g. `| head`): not an error of ours.
        return 0


if __name__ == "__main__":
    # Re-enter through the importable module so that `UsageError` is one class for everyone
    # (under `python -m powersvc.cli` this file is `__main__`, distinct from `powersvc.cli`).
    from powersvc.cli import main as _main

    sys.exit(_main())
