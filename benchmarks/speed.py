"""Speed benchmarks (all measured in one run, on this machine; medians of repeats where stated).

* replay throughput: ``service.replay_log`` (what ``powersvc replay`` runs: open_log, the engine, a record at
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
* cost of one battery-EKF step and one prediction (median of many calls).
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
    from powersvc.service import replay_log

    ours, ours_j2, raw = [], [], []
    n_samples = n_msgs = n_raw = 0
    n_msgs = open_log(tlog).n_messages
    for _ in range(repeats):
        # The replay path itself (powersvc replay without an output file): open_log, one engine,
        # samples in blocks per record, a prediction record at 2 Hz of vehicle time, the summary;
        # once in one process, once with --jobs 2 (the forward model in a worker process).
        t0 = time.perf_counter()
        summary = replay_log(tlog, profile, rate_hz=2.0, progress=False)
        ours.append(time.perf_counter() - t0)
        n_samples = summary.n_samples
        t0 = time.perf_counter()
        replay_log(tlog, profile, rate_hz=2.0, progress=False, jobs=2)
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


#: Seconds the peer process may take to import, open its Zenoh session and connect (spawned interpreter).
PEER_START_TIMEOUT_S = 30.0


def _live_peer(port: int, zenoh_endpoint: str, rate_hz: float, conn) -> None:
    """The vehicle and the ground station of the live benchmark, in their own process (as they are in the
    field): a pymavlink sender on UDP and a Zenoh subscriber. Sends ``("ready",)`` once connected, runs
    until told to stop, then sends back the perf_counter time of every send (by sequence number) and of
    every first receipt of a prediction (by its t_s). perf_counter is CLOCK_MONOTONIC on Linux: one
    clock for both processes."""
    import os

    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    from powersvc.adapters import zenoh_out as zo
    from powersvc.config import ZenohOptions

    sent: dict[int, float] = {}
    received: dict[float, float] = {}

    def on_rec(rec) -> None:
        now = time.perf_counter()
        t_s = rec.record.get("t_s") if isinstance(rec.record, dict) else None
        # Between recomputes (2 Hz) the cached record is re-published: the first copy of each is timed.
        if t_s is not None and t_s not in received:
            received[t_s] = now

    sess = zo.open_session(ZenohOptions(mode="peer", connect=(zenoh_endpoint,), multicast_scouting=False))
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
            if k % int(rate_hz) == 0:
                mav.heartbeat_send(2, 12, 128 | 1, 0, 4)
            # The sequence number rides in LOCAL_POSITION_NED.x (it emits a sample); BATTERY_STATUS follows and
            # emits a second sample with the same x, which is not timed (first occurrence of each x only).
            mav.attitude_send(tb_ms, 0.01, 0.02, 0.0, 0.0, 0.0, 0.0)
            mav.extended_sys_state_send(0, 2)
            mav.local_position_ned_send(tb_ms, float(k), 0.0, -10.0, 0.5, 0.0, 0.0)
            sent[k] = time.perf_counter()  # the datagram is out (its packing is the sender's time, not ours)
            mav.battery_status_send(0, 0, 1, 32767, [3900, 3900, 3900, 3900] + [65535] * 6, 2000, 100, 100, 80, 0, 0)
            k += 1
            time.sleep(max(0.0, t0 + k / rate_hz - time.perf_counter()))
        time.sleep(0.2)  # the last publications in flight
    finally:
        sender.close()
        sub.undeclare()
        sess.close()
    conn.send((sent, received))


def live_latency(profile, duration_s: float = 8.0, rate_hz: float = 20.0) -> dict[str, Any]:
    """Message-to-publish latency of the live path in this process; the sender and a subscriber run in a
    second process (the vehicle and the ground station), so that only the service's own work is on its
    interpreter, as in the field."""
    import multiprocessing as mp

    from powersvc.adapters import zenoh_out as zo
    from powersvc.adapters.live import LiveSource
    from powersvc.config import ZenohOptions
    from powersvc.engine import VehicleEngine
    from powersvc.service import freeze_startup_heap

    port = _free_port()
    zport = _free_port(socket.SOCK_STREAM)
    ep = f"tcp/127.0.0.1:{zport}"
    src = LiveSource(f"udpin:127.0.0.1:{port}")
    out = zo.ZenohOutput(ZenohOptions(mode="peer", listen=(ep,), multicast_scouting=False))
    pub = out.for_vehicle("1", profile=profile)
    eng = VehicleEngine(profile, vehicle="1")
    ctx = mp.get_context("spawn")
    mine, theirs = ctx.Pipe()
    peer = ctx.Process(target=_live_peer, args=(port, ep, rate_hz, theirs), daemon=True)
    peer.start()
    done_at: dict[int, float] = {}  # sequence number -> publish done, first sample of each
    compute = []
    n_pub = 0
    pub_of: dict[float, int] = {}  # record t_s -> the sequence number whose sample produced it
    sent: dict[int, float] = {}
    received: dict[float, float] = {}
    try:
        if not mine.poll(PEER_START_TIMEOUT_S):
            raise RuntimeError("live benchmark: the sender/subscriber process did not start")
        mine.recv()
        freeze_startup_heap()  # as Service.run does before its loop
        t_end = time.perf_counter() + duration_s
        while time.perf_counter() < t_end:
            for s in src.poll(0.05):
                a = time.perf_counter()
                eng.update(s)
                p = eng.prediction()
                pub.publish(p)
                n_pub += 1
                done = time.perf_counter()
                compute.append(done - a)
                key = int(round(s.pos_ned_m[0])) if math.isfinite(s.pos_ned_m[0]) else -1
                if key not in done_at:
                    done_at[key] = done
                    pub_of.setdefault(p.t_s, key)  # the first sample after a recompute produced the record
        mine.send("stop")
        if mine.poll(10.0):
            sent, received = mine.recv()
    finally:
        peer.join(5.0)
        if peer.is_alive():
            peer.terminate()
            peer.join(2.0)
        src.close()
        out.close()
    lat = [done_at[k] - sent[k] for k in sorted(done_at) if k in sent]
    sub_lat = [received[t] - done_at[k] for t, k in pub_of.items() if t in received and k in done_at]
    res = {"rate_hz": rate_hz, "duration_s": duration_s, "published": n_pub, "matched": len(lat),
           "sender": "second process"}
    if lat:
        # The first messages include session warm-up and the first prediction (JIT-like caches): drop 1 s.
        skip = int(rate_hz)
        arr = np.array(lat[skip:] if len(lat) > 2 * skip else lat) * 1e3
        res.update({"p50_ms": float(np.percentile(arr, 50)), "p99_ms": float(np.percentile(arr, 99)),
                    "max_ms": float(arr.max())})
        c = np.array(compute) * 1e3
        res.update({"compute_p50_ms": float(np.percentile(c, 50)), "compute_p99_ms": float(np.percentile(c, 99))})
    if sub_lat:
        arr = np.array(sub_lat) * 1e3
        res.update({"subscriber_received": len(sub_lat), "subscriber_p50_ms": float(np.percentile(arr, 50)),
                    "subscriber_p99_ms": float(np.percentile(arr, 99))})
    return res


def live_latency_runs(profile, runs: int = 3, duration_s: float = 30.0) -> dict[str, Any]:
    """:func:`live_latency` ``runs`` times (fresh sockets, sessions and peer each time): the run with the
    median p99 is reported, with every run's p99. A p99 of one 30 s run rests on its ~6 slowest of ~600
    messages, and on this shared machine it moves by about +-0.5 ms from run to run."""
    out = [live_latency(profile, duration_s=duration_s) for _ in range(runs)]
    ok = sorted((r for r in out if "p99_ms" in r), key=lambda r: r["p99_ms"])
    if not ok:
        return out[0]
    res = dict(ok[len(ok) // 2])
    res["p99_runs_ms"] = [r["p99_ms"] for r in out if "p99_ms" in r]
    res["runs"] = runs
    return res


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
        t0 = time.perf_counter()
        for s in stream:
            for e in engines:
                e.update(s)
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
        eng.prediction(force=True)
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
        ("live", lambda: live_latency_runs(profile, runs=1 if quick else 3, duration_s=3.0 if quick else 30.0)),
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

    print(json.dumps(run(Path(sys.argv[1]), load_profile("generic-1500"), quick=True), indent=1, default=str))
