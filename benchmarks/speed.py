"""Speed benchmarks (all measured in one run, on this machine; medians of repeats where stated).

* replay throughput: ``replay.replay_log`` (what ``powersvc replay`` runs: open_log, the engine, a record at
  2 Hz of vehicle time, the summary) over a suite tlog, vs pymavlink's raw ``recv_match`` parse of every message
  of the same tlog (ratio of messages/s);
* live latency: a pymavlink sender on loopback UDP -> LiveSource.poll -> engine.update -> prediction() ->
  VehiclePublisher.publish (Zenoh, peer on loopback); the sender and a Zenoh subscriber run in a second process
  (the vehicle and the ground station are not on the service's interpreter in the field either);
  message-to-publish from perf_counter (CLOCK_MONOTONIC, one clock for both processes: the sender records when
  each emitting message has been sent, by its sequence number), publish-to-subscriber from the subscriber's
  receipt of each new record;
* vehicles at 10 Hz per core: N engines each fed 10 samples and asked for prediction() 10 times per simulated
  second (the engine recomputes at its 2 Hz); N = the largest count whose work per simulated second < 1 s wall;
* simulator real-time factor for 1 and 10 vehicles: benchmarks/sim_speed.py (the simulator engineer's);
* cost of one battery-EKF step and one prediction (median of many calls);
* flood: the good vehicle's record rate while another system id sends 2 k, 5 k and 20 k datagrams/s
  (``flood_runs``), and the RSS of ``powersvc run`` after 10 000 datagrams from distinct system and
  component ids (``memory_runs``); on their own: ``python -m benchmarks.speed flood [DURATION_S]``.
"""
from __future__ import annotations

import json
import logging
import math
import socket
import statistics
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from powersvc.config import DEFAULT_RATE_HZ

log = logging.getLogger(__name__)


def _samples(tlog: Path, max_n: int | None = None):
    from powersvc.adapters.logs import open_log

    out = []
    for s in open_log(tlog):
        out.append(s)
        if max_n is not None and len(out) >= max_n:
            break
    return out


# ------------------------------------------------------------------------------------------------ replay
def replay_throughput(tlog: Path, profile, repeats: int = 3) -> dict[str, Any]:
    from pymavlink import mavutil

    from powersvc.adapters.logs import open_log
    from powersvc.replay import ReplayOptions, replay_log

    ours, ours_j2, raw = [], [], []
    n_samples = n_msgs = n_raw = 0
    n_msgs = open_log(tlog).n_messages
    for _ in range(repeats):
        # The replay path itself (powersvc replay without an output file): open_log, one engine,
        # samples in blocks per record, a prediction record at 2 Hz of vehicle time, the summary;
        # once in one process, once with --jobs 2 (the forward model in a worker process).
        t0 = time.perf_counter()
        summary = replay_log(tlog, profile, ReplayOptions(rate_hz=2.0, progress=False))
        ours.append(time.perf_counter() - t0)
        n_samples = summary.n_samples
        t0 = time.perf_counter()
        replay_log(tlog, profile, ReplayOptions(rate_hz=2.0, progress=False, jobs=2))
        ours_j2.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        conn = mavutil.mavlink_connection(str(tlog), dialect="ardupilotmega")
        c = 0
        while True:
            m = conn.recv_match(blocking=False)
            if m is None:
                break
            c += 1
        conn.close()
        raw.append(time.perf_counter() - t0)
        n_raw = c
    w_ours, w_j2, w_raw = statistics.median(ours), statistics.median(ours_j2), statistics.median(raw)
    return {"tlog_messages": n_msgs, "samples": n_samples, "raw_messages_parsed": n_raw,
            "ours_wall_s": w_ours, "ours_jobs2_wall_s": w_j2, "raw_wall_s": w_raw,
            "ours_samples_per_s": n_samples / w_ours, "ours_messages_per_s": n_msgs / w_ours,
            "ours_jobs2_messages_per_s": n_msgs / w_j2,
            "raw_messages_per_s": n_raw / w_raw, "ratio": (n_msgs / w_ours) / (n_raw / w_raw),
            "ratio_jobs2": (n_msgs / w_j2) / (n_raw / w_raw), "repeats": repeats}


def replay_decode_only(tlog: Path) -> dict[str, Any]:
    """open_log alone (no engine): where the replay time goes."""
    from powersvc.adapters.logs import open_log

    t0 = time.perf_counter()
    src = open_log(tlog)
    n = sum(1 for _ in src)
    w = time.perf_counter() - t0
    return {"samples": n, "wall_s": w, "messages_per_s": src.n_messages / w}


# ------------------------------------------------------------------------------------------------ live
def _free_port(kind=socket.SOCK_DGRAM) -> int:
    s = socket.socket(socket.AF_INET, kind)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


#: The live fleet variant: vehicles on one link, and the most a burst arrives after its tick (s).
FLEET_LINK_VEHICLES = 10
FLEET_LINK_JITTER_S = 0.02
#: Seconds the peer process may take to import, open its Zenoh session and connect (spawned interpreter).
PEER_START_TIMEOUT_S = 30.0


def _live_peer(port: int, zenoh_endpoint: str, rate_hz: float, conn, n_vehicles: int = 1, jitter_s: float = 0.0,
               seed: int = 0) -> None:
    """The vehicles and the ground station of the live benchmark, in their own process (as they are in the
    field): a pymavlink sender on UDP and a Zenoh subscriber. Each tick, every vehicle (system ids 1..N, in
    a shuffled order) sends its burst, each burst delayed by a uniform random 0..``jitter_s`` (a radio link's
    scheduling; seeded). Sends ``("ready",)`` once connected, runs until told to stop, then sends back the
    perf_counter time of every burst sent (by (vehicle, sequence number)) and of every first receipt of a
    prediction record (by (vehicle, t_s)). perf_counter is CLOCK_MONOTONIC on Linux: one clock for both
    processes."""
    import os

    import numpy as np

    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    from powersvc.adapters import zenoh_out as zo
    from powersvc.config import ZenohOptions

    rng = np.random.default_rng(seed)
    sent: dict[tuple[str, int], float] = {}
    received: dict[tuple[str, float], float] = {}

    def on_rec(rec) -> None:
        now = time.perf_counter()
        r = rec.record if isinstance(rec.record, dict) else {}
        key = (r.get("vehicle"), r.get("t_s"))
        # A stale vehicle's last record is re-published: the first copy of each is timed.
        if key[1] is not None and key not in received:
            received[key] = now

    # loopback only: the subscriber needs no listener reachable from other machines
    sess = zo.open_session(ZenohOptions(mode="peer", connect=(zenoh_endpoint,), listen=("tcp/127.0.0.1:0",),
                                        multicast_scouting=False))
    sub = zo.subscribe(sess, "powersvc/*/prediction", on_rec)
    sender = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1,
                                        dialect="ardupilotmega")
    mav = sender.mav
    time.sleep(0.5)  # let the sessions connect
    conn.send(("ready",))
    t0 = time.perf_counter()
    k = 0
    try:
        while not conn.poll(0):
            tb_ms = 10_000 + int(k * 1000 / rate_hz)
            t_tick = t0 + k / rate_hz
            offsets = np.sort(rng.uniform(0.0, jitter_s, n_vehicles)) if jitter_s > 0 else np.zeros(n_vehicles)
            for sysid, off in zip(rng.permutation(n_vehicles) + 1, offsets):
                time.sleep(max(0.0, t_tick + off - time.perf_counter()))
                mav.srcSystem = int(sysid)
                if k % max(1, int(rate_hz)) == 0:
                    mav.heartbeat_send(2, 12, 128 | 1, 0, 4)
                # Message k carries time_boot_ms 10 s + k / rate: a record's t_s (seconds since the vehicle's
                # first sample) names the burst it reflects. Timed from its first datagram (conservative: the
                # later ones of the burst go out some 10 us after it).
                mav.attitude_send(tb_ms, 0.01, 0.02, 0.0, 0.0, 0.0, 0.0)
                sent[(str(sysid), k)] = time.perf_counter()  # the datagram is out (packing is the sender's time)
                mav.extended_sys_state_send(0, 2)
                mav.local_position_ned_send(tb_ms, float(k), 0.0, -10.0, 0.5, 0.0, 0.0)
                mav.battery_status_send(0, 0, 1, 32767, [3900, 3900, 3900, 3900] + [65535] * 6, 2000, 100, 100, 80,
                                        0, 0)
            k += 1
            time.sleep(max(0.0, t0 + k / rate_hz - time.perf_counter()))
        time.sleep(0.2)  # the last publications in flight
    finally:
        sender.close()
        sub.undeclare()
        sess.close()
    conn.send((sent, received))


def _end_peer(peer) -> None:
    """Wait for a benchmark's peer process to end; terminate it if it does not."""
    peer.join(5.0)
    if peer.is_alive():
        peer.terminate()
        peer.join(2.0)


class _TimedPublisher:
    """A vehicle's Zenoh publisher that notes when each record's put returned (perf_counter, by
    (vehicle, t_s)), with the record's predicted_from_t_s."""

    def __init__(self, pub, done: dict) -> None:
        self._pub, self._done = pub, done

    def publish(self, p) -> None:
        self._pub.publish(p)
        self._done.setdefault((p.vehicle, p.t_s), (time.perf_counter(), p.predicted_from_t_s))

    def publish_power(self, rec) -> None:
        self._pub.publish_power(rec)

    def publish_state(self, rec) -> None:
        self._pub.publish_state(rec)

    def publish_gone(self, t_s: float, reason: str) -> None:
        self._pub.publish_gone(t_s, reason)

    def publish_pack_state(self, record) -> None:
        self._pub.publish_pack_state(record)

    def close(self) -> None:
        self._pub.close()


class _TimedOutput:
    """The service's ZenohOutput, with its prediction publishers timed."""

    def __init__(self, out) -> None:
        self._out, self.done = out, {}

    def for_vehicle(self, vehicle: str, profile=None):
        return _TimedPublisher(self._out.for_vehicle(vehicle, profile=profile), self.done)

    def drop_vehicle(self, vehicle: str) -> None:
        self._out.drop_vehicle(vehicle)

    def pack_state_feed(self):
        return self._out.pack_state_feed()

    def close(self) -> None:
        self._out.close()


def live_latency(profile, duration_s: float = 8.0, rate_hz: float = 20.0, n_vehicles: int = 1,
                 jitter_s: float = 0.0, seed: int = 0) -> dict[str, Any]:
    """Message-to-publish latency of the live service: ``Service.step`` in this process, as ``powersvc
    run`` loops it (LiveSource on UDP, one engine per vehicle, Zenoh peer, records at the default rate);
    the sender (``n_vehicles`` on one link, arrivals jittered by up to ``jitter_s``) and a subscriber run
    in a second process (the vehicles and the ground station), so that only the service's own work is on
    its interpreter, as in the field. A record's latency is from the send of the first datagram of the
    burst it reflects (its vehicle and t_s) to the return of its Zenoh put."""
    import multiprocessing as mp

    from powersvc.adapters import zenoh_out as zo
    from powersvc.adapters.live import LiveOptions, LiveSource
    from powersvc.config import ServiceConfig, ZenohOptions
    from powersvc.engine import VehicleEngine
    from powersvc.service import Service, freeze_startup_heap

    port = _free_port()
    zport = _free_port(socket.SOCK_STREAM)
    ep = f"tcp/127.0.0.1:{zport}"
    run_s: list[float] = []

    class TimedEngine(VehicleEngine):
        def refresh(self) -> None:
            a = time.perf_counter()
            super().refresh()
            run_s.append(time.perf_counter() - a)

    cfg = ServiceConfig(mavlink=f"udpin:127.0.0.1:{port}", profile=profile.name, mavlink_out=False)
    src = LiveSource(cfg.mavlink, LiveOptions(stale_after_s=cfg.stale_after_s, reconnect=True))
    out = _TimedOutput(zo.ZenohOutput(ZenohOptions(mode="peer", listen=(ep,), multicast_scouting=False)))
    svc = Service(cfg, source=src, zenoh_output=out, profile=profile, engine_factory=TimedEngine)
    ctx = mp.get_context("spawn")
    mine, theirs = ctx.Pipe()
    peer = ctx.Process(target=_live_peer, args=(port, ep, rate_hz, theirs, n_vehicles, jitter_s, seed), daemon=True)
    peer.start()
    sent: dict[tuple[str, int], float] = {}
    received: dict[tuple[str, float], float] = {}
    try:
        if not mine.poll(PEER_START_TIMEOUT_S):
            raise RuntimeError("live benchmark: the sender/subscriber process did not start")
        mine.recv()
        freeze_startup_heap()  # as Service.run does before its loop
        t_end = time.perf_counter() + duration_s
        while time.perf_counter() < t_end:
            svc.step(svc.poll_timeout_s())  # as Service.run
        mine.send("stop")
        if mine.poll(10.0):
            sent, received = mine.recv()
    finally:
        _end_peer(peer)
        svc.close()
        out.close()
    # (vehicle, t_s) of a record -> the burst it reflects: t_s = k / rate on the vehicle's clock
    burst = {key: (key[0], int(round(key[1] * rate_hz))) for key in out.done}
    rows = sorted((key, done, frm) for key, (done, frm) in out.done.items() if burst[key] in sent)
    # Each vehicle's first record includes session warm-up and its first forward model (caches): dropped.
    firsts = {min((r for r in rows if r[0][0] == veh), key=lambda r: r[0][1])[0] for veh in {r[0][0] for r in rows}}
    rows = [r for r in rows if r[0] not in firsts] or rows
    lat = [done - sent[burst[key]] for key, done, _ in rows]
    age = [key[1] - frm for key, _, frm in rows if math.isfinite(frm)]
    sub_lat = [received[key] - sent[burst[key]] for key, _, _ in rows if key in received]
    res = {"rate_hz": rate_hz, "publish_hz": cfg.rate_hz, "duration_s": duration_s, "matched": len(lat),
           "vehicles": n_vehicles, "jitter_ms": jitter_s * 1e3, "sender": "second process",
           "idle_runs": sum(v.n_idle_runs for v in svc.vehicles.values()),
           "inline_runs": sum(v.n_inline_runs for v in svc.vehicles.values())}
    if lat:
        arr = np.array(lat) * 1e3
        res.update({"latencies_ms": [float(x) for x in arr], "p50_ms": float(np.percentile(arr, 50)),
                    "p99_ms": float(np.percentile(arr, 99)), "max_ms": float(arr.max())})
    if age:
        res.update({"figures_age_p50_s": float(np.percentile(age, 50)), "figures_age_max_s": float(max(age))})
    if run_s:
        c = np.array(run_s) * 1e3
        res.update({"model_run_p50_ms": float(np.percentile(c, 50)), "model_run_p99_ms": float(np.percentile(c, 99))})
    if sub_lat:
        arr = np.array(sub_lat) * 1e3
        res.update({"subscriber_received": len(sub_lat), "subscriber_p50_ms": float(np.percentile(arr, 50)),
                    "subscriber_p99_ms": float(np.percentile(arr, 99))})
    return res


def live_latency_runs(profile, runs: int = 3, duration_s: float = 60.0, **kw) -> dict[str, Any]:
    """:func:`live_latency` ``runs`` times (fresh sockets, sessions, service and peer each time; ``kw``
    passed on, the seed varied per run), pooled: at the default 2 Hz a run of 60 s gives ~120 records
    per vehicle, so a p99 of one run rests on its one or two slowest records; the pooled p99 on ~4 of
    ~360. Each run's p99 is reported too."""
    seed = kw.pop("seed", 0)
    out = [live_latency(profile, duration_s=duration_s, seed=seed + i, **kw) for i in range(runs)]
    ok = [r for r in out if "p99_ms" in r]
    if not ok:
        return out[0]
    lat = np.concatenate([r["latencies_ms"] for r in ok])
    res = {k: v for k, v in ok[0].items() if k != "latencies_ms"}
    res.update({"p50_ms": float(np.percentile(lat, 50)), "p99_ms": float(np.percentile(lat, 99)),
                "max_ms": float(lat.max()), "matched": int(len(lat)), "runs": runs,
                "p99_runs_ms": [r["p99_ms"] for r in ok],
                "idle_runs": sum(r["idle_runs"] for r in ok), "inline_runs": sum(r["inline_runs"] for r in ok),
                "subscriber_received": sum(r.get("subscriber_received", 0) for r in ok)})
    for key in ("figures_age_max_s", "model_run_p99_ms", "subscriber_p99_ms"):
        vals = [r[key] for r in ok if key in r]
        if vals:
            res[key] = max(vals)
    for key in ("figures_age_p50_s", "model_run_p50_ms", "subscriber_p50_ms"):
        vals = [r[key] for r in ok if key in r]
        if vals:
            res[key] = float(np.median(vals))
    return res


# ------------------------------------------------------------------------------------------------ flood
#: Foreign traffic of the flood benchmark (datagrams/s from another system id; issue 12's figures).
FLOOD_RATES_HZ = (2000.0, 5000.0, 20000.0)
#: The good vehicle's telemetry: 10 Hz stream groups of 4-5 datagrams (as the live benchmark's sender).
FLOOD_GOOD_RATE_HZ = 10.0
#: Seconds of the good vehicle alone before the flood (admitted, its first records out) and after it.
FLOOD_LEAD_S = 2.0
FLOOD_TAIL_S = 0.5
#: The forged system id, and the frames of its flood: LOCAL_POSITION_NED with the clock advancing
#: (each one parsed is a sample, an engine update: the costliest kind of foreign datagram).
FLOOD_SYSID = 2
FLOOD_RING_DATAGRAMS = 1024
#: Frames per flood datagram: one (as autopilots and routers send), and as many as fit an Ethernet
#: MTU (1472 bytes of UDP payload / 42 bytes per MAVLink 2 LOCAL_POSITION_NED frame = 35; 32 used),
#: a flood that costs a reader who parses whole datagrams 32 times as much.
FLOOD_FRAMES_PER_DATAGRAM = (1, 32)
#: Memory benchmark: datagrams from distinct (system id, component id) pairs, every system id first
#: from its autopilot component (so each would start an engine if admitted).
MEMORY_DATAGRAMS = 10_000
MEMORY_SEND_RATE_HZ = 5000.0
#: Seconds given to ``powersvc run`` to start, and to settle after the datagrams (records, GC).
MEMORY_START_TIMEOUT_S = 30.0
MEMORY_SETTLE_S = 2.0


def _flood_peer(port: int, rate_hz: float, duration_s: float, conn, frames_per_datagram: int = 1) -> None:
    """Second process: vehicle 1's 10 Hz stream throughout; ``rate_hz`` datagrams/s from
    ``FLOOD_SYSID`` during ``duration_s`` after ``FLOOD_LEAD_S``. Plain sockets, frames packed ahead.
    Sends back the perf_counter of the flood's start and end and the counts sent."""
    import os

    os.environ.setdefault("MAVLINK20", "1")
    from powersvc.adapters.mavlink_decode import mavlink, new_mavlink

    good, bad = new_mavlink(), new_mavlink()
    good.srcSystem, good.srcComponent = 1, 1
    bad.srcSystem, bad.srcComponent = FLOOD_SYSID, 1
    f = frames_per_datagram
    ring = [b"".join(bad.local_position_ned_encode(10_000 + k * f + j, float(k), 0.0, -10.0, 1.0, 0.0, 0.0).pack(bad)
                     for j in range(f)) for k in range(FLOOD_RING_DATAGRAMS)]
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    addr = ("127.0.0.1", port)

    def burst(k: int) -> None:
        t_ms = 10_000 + int(k * 1000 / FLOOD_GOOD_RATE_HZ)
        frames = [good.attitude_encode(t_ms, 0.01, 0.02, 0.0, 0.0, 0.0, 0.0),
                  good.extended_sys_state_encode(0, mavlink.MAV_LANDED_STATE_IN_AIR),
                  good.local_position_ned_encode(t_ms, float(k), 0.0, -10.0, 0.5, 0.0, 0.0),
                  good.battery_status_encode(0, 0, 1, 32767, [3900] * 4 + [65535] * 6, 2000, 100, 100, 80)]
        if k % int(FLOOD_GOOD_RATE_HZ) == 0:
            frames.insert(0, good.heartbeat_encode(2, 12, 128 | 1, 0, 4))
        for f in frames:
            sock.sendto(f.pack(good), addr)

    conn.send(("ready",))
    t0 = time.perf_counter()
    t_start, t_stop = t0 + FLOOD_LEAD_S, t0 + FLOOD_LEAD_S + duration_s
    t_end = t_stop + FLOOD_TAIL_S
    k = n_flood = 0
    next_burst = t0
    while True:
        now = time.perf_counter()
        if now >= t_end:
            break
        if now >= next_burst:
            burst(k)
            k += 1
            next_burst = t0 + k / FLOOD_GOOD_RATE_HZ
        if t_start <= now < t_stop:
            due = int((now - t_start) * rate_hz)
            while n_flood < due:
                sock.sendto(ring[n_flood % FLOOD_RING_DATAGRAMS], addr)
                n_flood += 1
        time.sleep(0.0005)
    sock.close()
    conn.send({"t_start": t_start, "t_stop": t_stop, "flood_sent": n_flood, "good_bursts": k})


class _CountingOutput:
    """A ZenohOutput stand-in that notes each prediction record: (perf_counter, vehicle, t_s, stale)."""

    def __init__(self) -> None:
        self.records: list[tuple[float, str, float, bool]] = []

    def for_vehicle(self, vehicle: str, profile=None):
        return self

    def publish(self, p) -> None:
        self.records.append((time.perf_counter(), p.vehicle, p.t_s, p.stale))

    def publish_power(self, _rec) -> None:
        pass

    def publish_state(self, _rec) -> None:
        pass

    def publish_gone(self, _t_s, _reason) -> None:
        pass

    def publish_pack_state(self, _record) -> None:
        pass

    def drop_vehicle(self, _vehicle: str) -> None:
        pass

    def pack_state_feed(self):
        return None

    def close(self) -> None:
        pass


def flood_record_rate(profile, rate_hz: float, duration_s: float = 10.0, frames_per_datagram: int = 1
                      ) -> dict[str, Any]:
    """The good vehicle's record rate while another system id floods the link with ``rate_hz``
    datagrams/s (of ``frames_per_datagram`` frames each): ``Service.step`` looped in this process as
    ``powersvc run`` does (LiveSource on loopback UDP, default limits, records at the default rate;
    the records counted at the output instead of Zenoh), the vehicle and the flood sent from a
    second process."""
    import multiprocessing as mp

    from powersvc.config import ServiceConfig
    from powersvc.service import Service, freeze_startup_heap

    port = _free_port()
    cfg = ServiceConfig(mavlink=f"udpin:127.0.0.1:{port}", profile=profile.name, mavlink_out=False,
                        zenoh_enabled=False)
    out = _CountingOutput()
    svc = Service(cfg, zenoh_output=out, profile=profile)
    ctx = mp.get_context("spawn")
    mine, theirs = ctx.Pipe()
    peer = ctx.Process(target=_flood_peer, args=(port, rate_hz, duration_s, theirs, frames_per_datagram),
                       daemon=True)
    peer.start()
    info: dict[str, Any] = {}
    try:
        if not mine.poll(PEER_START_TIMEOUT_S):
            raise RuntimeError("flood benchmark: the sender process did not start")
        mine.recv()
        freeze_startup_heap()
        cpu0, wall0 = time.process_time(), time.perf_counter()
        while not mine.poll(0):
            svc.step(svc.poll_timeout_s())
        info = mine.recv()
        cpu_s, wall_s = time.process_time() - cpu0, time.perf_counter() - wall0
        drops = dict(svc.source.drops.counts)
        assemblers = {sid: a.n_emitted for sid, a in svc.source.decoder.assemblers.items()}
    finally:
        _end_peer(peer)
        svc.close()
    t0, t1 = info["t_start"], info["t_stop"]
    good = [r for r in out.records if r[1] == "1" and t0 <= r[0] < t1]
    fresh = [r for r in good if not r[3]]
    t_s = [r[2] for r in good]
    return {"flood_hz_asked": rate_hz, "flood_hz_sent": info["flood_sent"] / duration_s, "duration_s": duration_s,
            "frames_per_datagram": frames_per_datagram,
            "good_records": len(good), "good_record_hz": len(good) / duration_s,
            "good_fresh_record_hz": len(fresh) / duration_s, "configured_hz": cfg.rate_hz,
            "good_t_s_span": (max(t_s) - min(t_s)) if t_s else math.nan,
            "drops": drops, "vehicles": sorted(svc.vehicles), "samples_by_sysid": assemblers,
            "loop_cpu_fraction": cpu_s / wall_s}


def flood_runs(profile, rates=FLOOD_RATES_HZ, duration_s: float = 10.0,
               frames=FLOOD_FRAMES_PER_DATAGRAM) -> dict[str, Any]:
    """:func:`flood_record_rate` for each foreign rate and datagram size (a fresh service and sender each)."""
    return {"rows": [flood_record_rate(profile, r, duration_s, f) for f in frames for r in rates],
            "duration_s": duration_s}


def _rss_kb(pid: int) -> dict[str, int]:
    """VmRSS and VmHWM (peak) of a process, kB (proc(5))."""
    out = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(("VmRSS:", "VmHWM:")):
            k, v = line.split(":", 1)
            out[k] = int(v.split()[0])
    return out


def memory_distinct_ids(profile_name: str = "generic-1500", max_vehicles: int | None = None,
                        n_datagrams: int = MEMORY_DATAGRAMS) -> dict[str, Any]:
    """RSS of ``powersvc run`` (a subprocess, no Zenoh) before and after ``n_datagrams`` datagrams
    from distinct (system id, component id) pairs: component ids 1, 2, ... in turn, each over all
    255 system ids (LOCAL_POSITION_NED: from component 1 a sample, an engine if admitted)."""
    import subprocess
    import sys

    from powersvc.adapters.mavlink_decode import new_mavlink

    port = _free_port()
    argv = [sys.executable, "-m", "powersvc", "--log-level", "INFO", "run", "--mavlink",
            f"udpin:127.0.0.1:{port}", "--profile", profile_name, "--no-zenoh", "--no-mavlink-out"]
    if max_vehicles is not None:
        argv += ["--max-vehicles", str(max_vehicles)]
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        t_end = time.monotonic() + MEMORY_START_TIMEOUT_S
        started = False
        while time.monotonic() < t_end and proc.poll() is None and not started:
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
                try:
                    probe.bind(("127.0.0.1", port))
                except OSError:
                    started = True  # the service holds the port
            time.sleep(0.1)
        if not started:
            raise RuntimeError("memory benchmark: powersvc run did not start")
        time.sleep(MEMORY_SETTLE_S)
        before = _rss_kb(proc.pid)
        mav = new_mavlink()
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        t0 = time.perf_counter()
        for k in range(n_datagrams):
            mav.srcComponent, mav.srcSystem = 1 + k // 255, 1 + k % 255
            sock.sendto(mav.local_position_ned_encode(10_000 + k, 0.0, 0.0, -10.0, 0.0, 0.0, 0.0).pack(mav),
                        ("127.0.0.1", port))
            time.sleep(max(0.0, t0 + (k + 1) / MEMORY_SEND_RATE_HZ - time.perf_counter()))
        sock.close()
        time.sleep(MEMORY_SETTLE_S)
        after = _rss_kb(proc.pid)
    finally:
        proc.terminate()
        try:
            _, err = proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            _, err = proc.communicate()
    return {"datagrams": n_datagrams, "pairs": n_datagrams, "system_ids": min(255, n_datagrams),
            "max_vehicles": max_vehicles, "rss_before_kb": before["VmRSS"], "rss_after_kb": after["VmRSS"],
            "rss_peak_kb": after["VmHWM"], "rss_growth_kb": after["VmRSS"] - before["VmRSS"],
            "admitted": err.count(" admitted ("), "engines": err.count(": engine started")}


def memory_runs(profile_name: str = "generic-1500") -> dict[str, Any]:
    """At the default limit, and with every system id admitted (the cost the limit saves)."""
    from powersvc.config import DEFAULT_MAX_VEHICLES, MAX_VEHICLES_LIMIT

    return {"default": dict(memory_distinct_ids(profile_name), max_vehicles=DEFAULT_MAX_VEHICLES),
            "all": memory_distinct_ids(profile_name, max_vehicles=MAX_VEHICLES_LIMIT)}


def flood_benchmarks(profile, *, duration_s: float = 10.0) -> dict[str, Any]:
    """The flood rows of docs/BENCHMARKS.md on their own: record rate under foreign traffic, memory."""
    return {"flood": flood_runs(profile, duration_s=duration_s), "memory_ids": memory_runs()}


# ------------------------------------------------------------------------------------------------ fleet
def vehicles_per_core(tlog: Path, profile, sim_s: float = 20.0, max_n: int = 400) -> dict[str, Any]:
    """Largest N with (N engines at 10 Hz for sim_s simulated s) taking < sim_s wall."""
    from powersvc.engine import VehicleEngine

    samples = _samples(tlog)
    # 10 Hz stream: the first sample of each 0.1 s slot, from the in-air part (after 30 s).
    t = np.array([s.t_s for s in samples])
    start = t[0] + 30.0
    picked, nxt = [], start
    for s in samples:
        if s.t_s >= nxt:
            picked.append(s)
            nxt = s.t_s + 0.1
        if s.t_s > start + sim_s + 5:
            break
    stream = picked[: int(sim_s * 10)]
    sim_len = len(stream) / 10.0

    def run(n: int) -> float:
        engines = [VehicleEngine(profile, vehicle=str(i)) for i in range(n)]
        # warm-up: every engine through the first 30 s (filters initialised, as in flight)
        for e in engines:
            for s in samples[:50]:
                e.update(s)
        # What Service does per vehicle: every sample updates the engine; every 5th (2 Hz records at 10 Hz
        # telemetry) runs the forward model (refresh, idle time in the service) and builds the record.
        every = int(round(10.0 / DEFAULT_RATE_HZ))
        t0 = time.perf_counter()
        for k, s in enumerate(stream):
            for e in engines:
                e.update(s)
                if k % every == 0:
                    e.refresh()
                    e.prediction()
        return time.perf_counter() - t0

    probe = 5
    w = run(probe)
    per_vehicle_s = w / probe / sim_len          # wall per vehicle per simulated second
    est = int(1.0 / per_vehicle_s) if per_vehicle_s > 0 else max_n
    est = max(1, min(est, max_n))
    # verify around the estimate
    n = est
    wall = run(n) / sim_len
    while wall >= 1.0 and n > 1:
        n = max(1, int(n * 0.9))
        wall = run(n) / sim_len
    return {"per_vehicle_wall_ms_per_sim_s": per_vehicle_s * 1e3, "n_at_10hz": n,
            "verified_wall_per_sim_s": wall, "sim_s": sim_len, "estimate_from_probe": est}


# ------------------------------------------------------------------------------------------------ micro
def micro_costs(tlog: Path, profile, n_ekf: int = 2000, n_pred: int = 60) -> dict[str, Any]:
    from powersvc.engine import VehicleEngine

    samples = _samples(tlog)
    samples = samples[: len(samples) // 2]   # mid-flight state (in the air, filter converged)
    eng = VehicleEngine(profile)
    for s in samples[:-200]:
        eng.update(s)
    # engine updates first (the EKF micro-benchmark below moves the filter's clock ahead of the samples)
    upd = []
    for s in samples[-200:]:
        a = time.perf_counter()
        eng.update(s)
        upd.append(time.perf_counter() - a)
    ekf = eng.ekf
    last = samples[-1]
    t0 = float(eng.t_s)
    v, i = float(last.voltage_v), float(last.current_a)
    pw = float(eng._model_w) if math.isfinite(eng._model_w) else v * i
    if not (math.isfinite(v) and math.isfinite(i)):
        v, i = 15.5, 15.0
    costs = []
    for k in range(n_ekf):
        a = time.perf_counter()
        ekf.step(t0 + 0.1 * (k + 1), v, i, pw)
        costs.append(time.perf_counter() - a)
    preds = []
    for _ in range(n_pred):
        a = time.perf_counter()
        eng.refresh()
        eng.prediction()
        preds.append(time.perf_counter() - a)
    return {"ekf_step_us": float(np.median(costs) * 1e6), "engine_update_us": float(np.median(upd) * 1e6),
            "prediction_ms": float(np.median(preds) * 1e3), "n_ekf": n_ekf, "n_pred": n_pred,
            "mission_in_prediction": eng.plan is not None}


def sim_rtf(runs: int = 3, sim_s: float = 40.0, vehicles=(1, 10)) -> dict[str, Any]:
    from benchmarks import sim_speed

    out = {}
    for n in vehicles:
        rtfs = [sim_speed.one_run(n, sim_s)[0] for _ in range(runs)]
        out[str(n)] = {"rtf_median": statistics.median(rtfs), "runs": rtfs, "sim_s": sim_s}
    return out


def run(tlog: Path, profile, *, quick: bool = False) -> dict[str, Any]:
    warnings.simplefilter("ignore", RuntimeWarning)
    res: dict[str, Any] = {"tlog": str(tlog)}
    steps = [
        ("micro", lambda: micro_costs(tlog, profile, n_ekf=500 if quick else 2000, n_pred=20 if quick else 60)),
        ("replay", lambda: replay_throughput(tlog, profile, repeats=1 if quick else 3)),
        ("replay_decode_only", lambda: replay_decode_only(tlog)),
        ("live", lambda: live_latency_runs(profile, runs=1 if quick else 3, duration_s=3.0 if quick else 60.0)),
        # A ground station's link: 10 vehicles at 10 Hz, each burst up to 20 ms late (seeded).
        ("live_fleet", lambda: live_latency_runs(profile, runs=1 if quick else 2, duration_s=3.0 if quick else 60.0,
                                                 rate_hz=10.0, n_vehicles=FLEET_LINK_VEHICLES,
                                                 jitter_s=FLEET_LINK_JITTER_S)),
        ("flood", lambda: flood_runs(profile, duration_s=3.0 if quick else 10.0)),
        ("memory_ids", lambda: memory_runs()),
        ("fleet", lambda: vehicles_per_core(tlog, profile, sim_s=5.0 if quick else 20.0)),
        ("sim", lambda: sim_rtf(runs=1 if quick else 3, sim_s=10.0 if quick else 40.0)),
    ]
    for name, fn in steps:
        t0 = time.perf_counter()
        try:
            res[name] = fn()
        except Exception as exc:  # one failing measurement must not lose the others; reported in the doc
            log.exception("speed benchmark %s failed", name)
            res[name] = {"error": f"{type(exc).__name__}: {exc}"}
        log.info("speed %s: %.1f s", name, time.perf_counter() - t0)
    return res


if __name__ == "__main__":  # pragma: no cover - manual use
    import sys

    logging.basicConfig(level=logging.INFO)
    from powersvc.core.profile import load_profile

    if sys.argv[1:2] == ["flood"]:  # python -m benchmarks.speed flood [DURATION_S]: the flood rows alone
        dur = float(sys.argv[2]) if len(sys.argv) > 2 else 10.0
        print(json.dumps(flood_benchmarks(load_profile("generic-1500"), duration_s=dur), indent=1, default=str))
    else:
        print(json.dumps(run(Path(sys.argv[1]), load_profile("generic-1500"), quick=True), indent=1, default=str))


__all__ = [
    "replay_throughput", "replay_decode_only", "FLEET_LINK_VEHICLES", "FLEET_LINK_JITTER_S", "PEER_START_TIMEOUT_S",
    "live_latency", "live_latency_runs", "FLOOD_RATES_HZ", "FLOOD_GOOD_RATE_HZ", "FLOOD_LEAD_S", "FLOOD_TAIL_S",
    "FLOOD_SYSID", "FLOOD_RING_DATAGRAMS", "FLOOD_FRAMES_PER_DATAGRAM", "MEMORY_DATAGRAMS", "MEMORY_SEND_RATE_HZ",
    "MEMORY_START_TIMEOUT_S", "MEMORY_SETTLE_S", "flood_record_rate", "flood_runs", "memory_distinct_ids",
    "memory_runs", "flood_benchmarks", "vehicles_per_core", "micro_costs", "sim_rtf", "run"
]
