"""powersvc behind MAVProxy, the router a companion computer runs (docs/gcs.md "Behind a MAVLink router").

powersim -> udp -> ``mavproxy.py --master=udpin:... --out=udpout:<powersvc> --out=udpout:<gcs> --daemon
--non-interactive`` -> ``powersvc run --mavlink udpin:<powersvc>``; a pymavlink listener on the GCS out.

What MAVProxy does with the traffic is its own rule (MAVProxy/mavproxy.py ``process_mavlink``: what
comes in on an ``--out`` goes to the master; modules/mavproxy_link.py ``master_callback``: what comes
from the master goes to every ``--out``): the vehicle's telemetry reaches powersvc and the GCS;
powersvc's HEARTBEAT and NAMED_VALUE_FLOAT go to the vehicle link, from where the autopilot forwards
them to its other links (docs/gcs.md), and a GCS on another ``--out`` of the same MAVProxy does not get
them. The test checks both, so a MAVProxy that changes the rule fails here and docs/gcs.md is updated.
"""
from __future__ import annotations

import collections
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from powersvc.adapters.mavlink_out import COMPANION_COMPONENT, NAMED_VALUES
from support.network import free_port, wait_for
from support.processes import stop_process

pytest.importorskip("MAVProxy", reason="MAVProxy is in the test extras (pip install -e '.[test]')")
from pymavlink import mavutil  # noqa: E402

#: Wall-clock budget for the chain to come up and powersvc's values to flow (MAVProxy starts in ~1-2 s,
#: powersvc in ~2 s; the simulator at 2x sends BATTERY_STATUS at ~2.5 Hz of wall time).
WAIT_S = 40.0
PSV_NAMES = {name for name, _ in NAMED_VALUES}
AUTOPILOT_COMPONENT = 1
#: The plausible range of a published SoC (docs/schema.md: the filter keeps -0.2..1.2, output check -0.25..1.25).
SOC_RANGE = (-0.25, 1.25)


def _mavproxy_cmd(master: int, svc: int, gcs: int, state_dir: Path) -> list[str]:
    exe = shutil.which("mavproxy.py", path=os.path.dirname(sys.executable)) or shutil.which("mavproxy.py")
    assert exe, "mavproxy.py not found beside the interpreter (pip install -e '.[test]')"
    return [sys.executable, exe, f"--master=udpin:127.0.0.1:{master}", f"--out=udpout:127.0.0.1:{svc}",
            f"--out=udpout:127.0.0.1:{gcs}", "--daemon", "--non-interactive", "--nowait",
            f"--state-basedir={state_dir}", "--default-modules="]


def _stop_group(proc: subprocess.Popen) -> None:
    """MAVProxy first (it flushes its log on SIGTERM), then whatever is left of the process group this
    test started (its log writer runs in a child process)."""
    stop_process(proc)
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass


def _companion_messages(tlog: Path) -> tuple[collections.Counter, dict[str, list[float]]]:
    """What MAVProxy logged from component 191 of system 1 (what it forwarded to the master): counts by
    (type, name), and the NAMED_VALUE_FLOAT values by name."""
    seen: collections.Counter = collections.Counter()
    values: dict[str, list[float]] = collections.defaultdict(list)
    f = mavutil.mavlink_connection(str(tlog))
    while (m := f.recv_match()) is not None:
        if m.get_srcSystem() == 1 and m.get_srcComponent() == COMPANION_COMPONENT:
            name = m.to_dict().get("name", "")
            seen[(m.get_type(), name)] += 1
            if m.get_type() == "NAMED_VALUE_FLOAT":
                values[name].append(m.value)
    f.close()
    return seen, values


def _drain(listener, seen: collections.Counter, timeout_s: float = 0.0) -> None:
    """Count what reached the GCS side by (type, source component, name): everything waiting, and what
    comes within ``timeout_s``."""
    while (m := listener.recv_match(blocking=timeout_s > 0, timeout=timeout_s or None)) is not None:
        seen[(m.get_type(), m.get_srcComponent(), m.to_dict().get("name", ""))] += 1
        timeout_s = 0.0


@pytest.fixture()
def chain(tmp_path):
    udp = socket.SOCK_DGRAM
    master, svc, gcs = free_port(udp), free_port(udp), free_port(udp)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    listener = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs}")
    state = tmp_path / "mavproxy"
    state.mkdir()
    procs: list[subprocess.Popen] = []
    mavproxy = subprocess.Popen(_mavproxy_cmd(master, svc, gcs, state), stdin=subprocess.DEVNULL,
                                stdout=open(tmp_path / "mavproxy.out", "w"), stderr=subprocess.STDOUT,
                                start_new_session=True, env=env)
    try:
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "powersvc", "run", "--mavlink", f"udpin:127.0.0.1:{svc}", "--profile",
             "generic-1500", "--rate", "4", "--no-zenoh", "--no-state"],
            stdout=subprocess.DEVNULL, stderr=open(tmp_path / "svc.err", "w"), env=env))
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "sim.cli", "--profile", "generic-1500", "--out", f"udpout:127.0.0.1:{master}",
             "--speedup", "2", "--duration", "300"],
            stdout=subprocess.DEVNULL, stderr=open(tmp_path / "sim.err", "w"), env=env))
        yield listener, mavproxy, state, tmp_path
    finally:
        for p in reversed(procs):
            stop_process(p)
        _stop_group(mavproxy)
        listener.close()


def test_telemetry_fans_out_through_mavproxy_and_powersvc_values_go_to_the_vehicle_link(chain):
    listener, mavproxy, state, tmp = chain
    gcs_seen: collections.Counter = collections.Counter()
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        _drain(listener, gcs_seen, timeout_s=0.5)
        if gcs_seen[("BATTERY_STATUS", AUTOPILOT_COMPONENT, "")] >= 10 and sum(gcs_seen.values()) > 500:
            break
    # powersvc has the same telemetry (the other --out): wait for a few rounds of its values in MAVProxy's log
    tlog = state / "mav.tlog"

    def enough() -> bool:
        _drain(listener, gcs_seen)   # the GCS side goes on listening while powersvc sends
        counts, _ = _companion_messages(tlog) if tlog.exists() else (collections.Counter(), {})
        return counts[("HEARTBEAT", "")] >= 2 and all(counts[("NAMED_VALUE_FLOAT", n)] >= 3 for n in PSV_NAMES)

    wait_for(enough, max(1.0, deadline - time.monotonic()), step_s=0.5)
    time.sleep(0.5)
    _drain(listener, gcs_seen)
    _stop_group(mavproxy)   # flushes MAVProxy's own log of what it forwarded
    assert tlog.exists(), (tmp / "mavproxy.out").read_text()[-2000:]
    companion, values = _companion_messages(tlog)

    # 1. the vehicle's telemetry reaches the GCS side through MAVProxy
    assert gcs_seen[("HEARTBEAT", AUTOPILOT_COMPONENT, "")] >= 1
    assert gcs_seen[("BATTERY_STATUS", AUTOPILOT_COMPONENT, "")] >= 10, dict(gcs_seen)
    # 2. ... and powersvc, which answers through MAVProxy with its heartbeat and every PSV_* value
    assert companion[("HEARTBEAT", "")] >= 2, (tmp / "svc.err").read_text()[-2000:]
    assert {n for (t, n) in companion if t == "NAMED_VALUE_FLOAT"} == PSV_NAMES
    assert min(companion[("NAMED_VALUE_FLOAT", n)] for n in PSV_NAMES) >= 3
    # 3. MAVProxy sends them to the vehicle link only: a GCS on another --out does not see them
    # the GCS side was listening all the while: as much as the wait above asked for (a count, not a rate, so a
    # loaded machine does not fail it)
    assert sum(gcs_seen.values()) > 500
    assert not any(c == COMPANION_COMPONENT for (_, c, _) in gcs_seen), dict(gcs_seen)
    # 4. what a GCS would show: PSV_SOC a fraction; a time left a positive number or NaN, never a 0 placeholder
    soc = [v for v in values["PSV_SOC"] if math.isfinite(v)]
    assert soc and all(SOC_RANGE[0] <= v <= SOC_RANGE[1] for v in soc)
    assert all(math.isnan(v) or v > 0.0 for n in ("PSV_HOVER", "PSV_CUR") for v in values[n])
