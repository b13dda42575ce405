"""Pack states on disk: one JSON file per vehicle and battery under the state directory.

File names: ``pack-<vehicle>.json`` for a pack without a serial number, ``pack-<vehicle>-sn-<serial>.json``
for one with (characters outside ``[A-Za-z0-9._-]`` hex-encoded). The content is the
``powersvc/pack_state/v2`` record itself (``PackState.to_json()``), the same JSON as on Zenoh.

Writes are atomic and survive power loss mid-write: the record goes to a temporary file in the same
directory, is flushed and ``fsync``-ed, ``os.replace``-d over the old file (atomic on POSIX), and the
directory is ``fsync``-ed so the rename itself is on disk. A crash at any point leaves either the old
file or the new one, never a torn one. Leftover temporary files (a crash between write and rename)
are never read and are removed when a store opens.

Reads never raise: a file that is not valid JSON, not a pack-state record, or unreadable is skipped
with a warning (the service then starts as without a saved state).

``save_later`` hands the write to one background thread (an ``fsync`` on an SD card can take tens of
milliseconds; the service loop must not wait for it); ``close`` writes what is pending, then stops it.
"""
from __future__ import annotations

import json
import logging
import os
import re
import tempfile
import threading
from pathlib import Path

from powersvc.estimation.pack_state import PackState, PackStateError

__all__ = [
    "PREFIX",
    "SUFFIX",
    "TMP_SUFFIX",
    "StateStore",
    "StateStoreError",
    "file_name",
    "read_state",
    "write_atomic",
]

log = logging.getLogger(__name__)

PREFIX = "pack-"
SUFFIX = ".json"
TMP_SUFFIX = ".tmp"
_SAFE = re.compile(r"[A-Za-z0-9._-]")


class StateStoreError(OSError):
    """The state directory cannot be used (not creatable, not a directory)."""


def _chunk(text: str) -> str:
    """Text as a file-name chunk: safe characters kept, others as ``%XX`` of their UTF-8 bytes."""
    return "".join(c if _SAFE.fullmatch(c) else "".join(f"%{b:02X}" for b in c.encode("utf-8")) for c in text)


def file_name(vehicle: str, battery_serial: str | None) -> str:
    v = _chunk(str(vehicle))
    return f"{PREFIX}{v}{SUFFIX}" if battery_serial is None else f"{PREFIX}{v}-sn-{_chunk(battery_serial)}{SUFFIX}"


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically and durably (module docstring)."""
    directory = path.parent
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=TMP_SUFFIX, dir=directory)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass  # already renamed or never created
        raise
    dfd = os.open(directory, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(dfd)  # the rename is a change of the directory: on disk only after this
    finally:
        os.close(dfd)


def read_state(path: Path) -> PackState | None:
    """One file's record, or None (with a warning) when it is not a readable pack-state record."""
    try:
        text = path.read_text(encoding="utf-8")
        return PackState.from_json(json.loads(text))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, PackStateError) as exc:
        log.warning("pack state %s ignored: %s", path, exc)
        return None


class StateStore:
    """The pack-state files of one state directory."""

    def __init__(self, directory: str | os.PathLike) -> None:
        self.directory = Path(directory)
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StateStoreError(f"state directory {self.directory}: {exc}") from exc
        if not self.directory.is_dir():
            raise StateStoreError(f"state directory {self.directory}: not a directory")
        for tmp in self.directory.glob(f"{PREFIX}*{SUFFIX}.*{TMP_SUFFIX}"):
            try:
                tmp.unlink()
                log.info("pack state: removed the leftover temporary file %s (a write was interrupted)", tmp)
            except OSError as exc:
                log.warning("pack state: cannot remove %s: %s", tmp, exc)
        self.n_written = 0
        self.n_failed = 0
        self._cond = threading.Condition()
        self._pending: dict[str, PackState] = {}
        self._closed = False
        self._thread: threading.Thread | None = None

    def path(self, state: PackState) -> Path:
        return self.directory / file_name(state.vehicle, state.battery_serial)

    # ------------------------------------------------------------------ read
    def load(self, vehicle: str) -> list[PackState]:
        """Every readable record of ``vehicle`` (any battery); bad files are skipped with a warning."""
        v = _chunk(str(vehicle))
        out = []
        for path in sorted({self.directory / f"{PREFIX}{v}{SUFFIX}", *self.directory.glob(f"{PREFIX}{v}-sn-*{SUFFIX}")}):
            if not path.exists():
                continue
            st = read_state(path)
            if st is None:
                continue
            if st.vehicle != str(vehicle):
                log.warning("pack state %s ignored: it is of vehicle %r", path, st.vehicle)
                continue
            out.append(st)
        return out

    # ------------------------------------------------------------------ write
    def save(self, state: PackState) -> bool:
        """Write one record now (atomically). False (logged) when the write failed."""
        path = self.path(state)
        try:
            write_atomic(path, json.dumps(state.to_json(), separators=(",", ":"), allow_nan=False))
        except (OSError, ValueError) as exc:
            self.n_failed += 1
            # said once, then at debug level: a full disk would otherwise log every save interval
            (log.warning if self.n_failed == 1 else log.debug)("pack state: cannot write %s: %s", path, exc)
            return False
        self.n_written += 1
        return True

    def save_later(self, state: PackState) -> None:
        """Queue a write for the background thread (the newest record per file wins)."""
        with self._cond:
            if self._closed:
                return
            self._pending[str(self.path(state))] = state
            if self._thread is None:
                self._thread = threading.Thread(target=self._writer, name="pack-state-writer", daemon=True)
                self._thread.start()
            self._cond.notify()

    def _writer(self) -> None:
        while True:
            with self._cond:
                while not self._pending and not self._closed:
                    self._cond.wait()
                if not self._pending and self._closed:
                    return
                _, state = self._pending.popitem()
            self.save(state)

    def close(self) -> None:
        """Write what is pending, then stop the writer."""
        with self._cond:
            self._closed = True
            self._cond.notify()
        if self._thread is not None:
            self._thread.join()
        for state in list(self._pending.values()):  # nothing left unless the writer never ran
            self.save(state)
        self._pending.clear()
