"""powersvc behind MAVProxy on a companion computer, a GCS on the autopilot's telemetry radio (docs/gcs.md
"Behind a MAVLink router").

The autopilot (powersim) has two links: ``--out udpout:<mavproxy master>`` (the companion's serial port) and
``--out udpout:<radio>`` (the telemetry radio, a pymavlink listener standing for the GCS), forwarding on (PX4's
MAV_x_FORWARD, docs/sim_mavlink.md "Forwarding"). On the companion ``mavproxy.py --master=udpin:...
--out=udpout:<powersvc> --out=udpout:<local gcs> --daemon --non-interactive`` fans the first link out to
``powersvc run --mavlink udpin:<powersvc>`` and to a second listener (a GCS on the companion's network).

What MAVProxy does with the traffic is its own rule (MAVProxy/mavproxy.py ``process_mavlink``: what comes in on
an ``--out`` goes to the master; modules/mavproxy_link.py ``master_callback``: what comes from the master goes to
every ``--out``). So powersvc's HEARTBEAT and NAMED_VALUE_FLOAT (component 191) go to the autopilot, which
forwards them to the radio: the GCS there sees them. The GCS on MAVProxy's other ``--out`` does not; the test
checks that too, so a MAVProxy that changes the rule fails here and docs/gcs.md is updated.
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
from dataclasses import dataclass
from pathlib import Path

import pytest

from powersvc.adapters.mavlink_out import COMPANION_COMPONENT, NAMED_VALUES
from support.network import free_port, wait_for
from support.processes import stop_process

pytest.importorskip("MAVProxy", reason="MAVProxy is in the test extras (pip install -e '.[test]')")
from pymavlink import mavutil  # noqa: E402

#: Wall-clock budget for the chain to come up and powersvc's values to flow (MAVProxy starts in ~1-2 s,
#: powersvc in ~2 s and publishes at --rate 4 Hz); generous so a loaded machine meets it: the test waits for
#: conditions and ends as soon as they hold.
WAIT_S = 60.0
#: After the radio side has everything, the local GCS goes on listening this long (wall) for anything from 191.
LOCAL_GCS_GRACE_S = 1.0
PSV_NAMES = {name for name, _ in NAMED_VALUES}
AUTOPILOT_COMPONENT = 1
#: The plausible range of a published SoC (docs/schema.md: the filter keeps -0.2..1.2, output check -0.25..1.25).
SOC_RANGE = (-0.25, 1.25)


def _mavproxy_cmd(master: int, svc: int, gcs: int, state_dir: Path) -> list[str]:
    """MAVProxy on the companion: the autopilot link as master, powersvc and a local GCS as outputs."""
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


@dataclass
class Chain:
    radio: object        # GCS on the autopilot's telemetry radio (the simulator's second output)
    local_gcs: object    # GCS on MAVProxy's second --out
    mavproxy: subprocess.Popen
    state: Path
    tmp: Path


def _popen(args: list[str], err: Path, env: dict) -> subprocess.Popen:
    return subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=open(err, "w"),
                            env=env)


@pytest.fixture()
def chain(tmp_path):
    udp = socket.SOCK_DGRAM
    master, svc, local, radio = (free_port(udp) for _ in range(4))
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    listeners = [mavutil.mavlink_connection(f"udpin:127.0.0.1:{radio}"),
                 mavutil.mavlink_connection(f"udpin:127.0.0.1:{local}")]
    state = tmp_path / "mavproxy"
    state.mkdir()
    procs: list[subprocess.Popen] = []
    mavproxy = subprocess.Popen(_mavproxy_cmd(master, svc, local, state), stdin=subprocess.DEVNULL,
                                stdout=open(tmp_path / "mavproxy.out", "w"), stderr=subprocess.STDOUT,
                                start_new_session=True, env=env)
    try:
        procs.append(_popen(
            [sys.executable, "-m", "powersvc", "run", "--mavlink", f"udpin:127.0.0.1:{svc}", "--profile",
             "generic-1500", "--rate", "4", "--no-zenoh", "--no-state"], tmp_path / "svc.err", env))
        procs.append(_popen(
            [sys.executable, "-m", "sim.cli", "--profile", "generic-1500", "--out", f"udpout:127.0.0.1:{master}",
             "--out", f"udpout:127.0.0.1:{radio}", "--mavlink-forward", "on", "--speedup", "2",
             "--duration", "300"], tmp_path / "sim.err", env))
        yield Chain(listeners[0], listeners[1], mavproxy, state, tmp_path)
    finally:
        for p in reversed(procs):
            stop_process(p)
        _stop_group(mavproxy)
        for listener in listeners:
            listener.close()


def _radio_values(radio, seen: collections.Counter, values: dict[str, list[float]]) -> None:
    """What reached the radio GCS: counts by (type, source component, name) and powersvc's values by name."""
    while (m := radio.recv_match(blocking=False)) is not None:
        name = m.to_dict().get("name", "")
        seen[(m.get_type(), m.get_srcComponent(), name)] += 1
        if m.get_type() == "NAMED_VALUE_FLOAT" and m.get_srcComponent() == COMPANION_COMPONENT:
            values[name].append(m.value)


def test_powersvc_values_reach_the_gcs_on_the_autopilots_radio_through_mavproxy_and_autopilot_forwarding(chain):
    radio_seen: collections.Counter = collections.Counter()
    local_seen: collections.Counter = collections.Counter()
    values: dict[str, list[float]] = collections.defaultdict(list)

    def arrived() -> bool:
        _radio_values(chain.radio, radio_seen, values)
        _drain(chain.local_gcs, local_seen)
        return (radio_seen[("HEARTBEAT", COMPANION_COMPONENT, "")] >= 1 and PSV_NAMES <= set(values)
                and any(math.isfinite(v) for v in values["PSV_SOC"])
                and local_seen[("BATTERY_STATUS", AUTOPILOT_COMPONENT, "")] >= 1)

    ok = wait_for(arrived, WAIT_S, step_s=0.2)
    deadline = time.monotonic() + LOCAL_GCS_GRACE_S
    while time.monotonic() < deadline:       # the local GCS goes on listening while powersvc sends
        _drain(chain.local_gcs, local_seen, timeout_s=0.2)
    _stop_group(chain.mavproxy)   # flushes MAVProxy's own log of what it sent to the master
    assert ok, (dict(radio_seen), (chain.tmp / "svc.err").read_text()[-2000:],
                (chain.tmp / "sim.err").read_text()[-2000:])

    # 1. the vehicle's telemetry reaches both GCSs: directly on the radio, through MAVProxy on the local one
    assert radio_seen[("HEARTBEAT", AUTOPILOT_COMPONENT, "")] >= 1
    assert local_seen[("HEARTBEAT", AUTOPILOT_COMPONENT, "")] >= 1
    # 2. powersvc's heartbeat and every PSV_* value from component 191 arrive at the radio GCS ...
    assert {n for (t, c, n) in radio_seen if t == "NAMED_VALUE_FLOAT" and c == COMPANION_COMPONENT} == PSV_NAMES
    # ... having gone through MAVProxy (its log of what it sent to the master holds them; powersvc talks to
    # MAVProxy alone, and the radio hears only the autopilot)
    tlog = chain.state / "mav.tlog"
    assert tlog.exists(), (chain.tmp / "mavproxy.out").read_text()[-2000:]
    companion, _ = _companion_messages(tlog)
    assert companion[("HEARTBEAT", "")] >= 1
    assert {n for (t, n) in companion if t == "NAMED_VALUE_FLOAT"} == PSV_NAMES
    # 3. MAVProxy sends them to its master only: the GCS on its other --out does not see them (MAVProxy's rule)
    assert not any(c == COMPANION_COMPONENT for (_, c, _) in local_seen), dict(local_seen)
    # 4. what the radio GCS would show: PSV_SOC a fraction; a time left a positive number or NaN, never a 0
    soc = [v for v in values["PSV_SOC"] if math.isfinite(v)]
    assert soc and all(SOC_RANGE[0] <= v <= SOC_RANGE[1] for v in soc)
    assert all(math.isnan(v) or v > 0.0 for n in ("PSV_HOVER", "PSV_CUR") for v in values[n])
