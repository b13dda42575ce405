"""Real-time factor of the simulator in lockstep (as fast as possible) with the MAVLink face's default
streams, for 1 and for 10 vehicles in one process; median of a few runs.

    .venv/bin/python benchmarks/sim_speed.py [--runs 3] [--sim-s 40] [--vehicles 1 10] [--rotor-model]

Each vehicle flies takeoff -> goto -> hover through the scenario pilot; its face sends its default
streams to a loopback UDP socket that nobody reads (so encoding and sending are paid, no client needed).
RTF = simulated seconds / wall seconds for the whole swarm (every vehicle advances by the simulated time).

``--rotor-model`` also times the shared rotor model per call as the service and the simulator use it:
``rotor_model.maneuver_power`` on one telemetry sample and ``rotor_model.rotor_power`` on one 8-step block
(best of 5 repeats, so other load on the machine shows less).
"""
from __future__ import annotations

import argparse
import logging
import os
import socket
import statistics
import sys
import time
import warnings

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from sim.dynamics import Integration  # noqa: E402
from sim.runner import Pacing, Runner  # noqa: E402
from sim.scenario import ScenarioPilot, parse_steps  # noqa: E402
from sim.vehicle import SimVehicle  # noqa: E402

STEPS = parse_steps([
    {"takeoff": {"alt_m": 10.0}},
    {"goto": {"north_m": 60.0, "east_m": 0.0, "alt_m": 10.0, "speed_m_s": 8.0}},
    {"hover": {"s": 1e6}},
], "benchmark")


def one_run(n_vehicles: int, sim_s: float, faces_on: bool = True, power_every: int | None = None) -> tuple[float, float]:
    from sim.mavlink_face import MavlinkFace

    sinks, faces = [], []
    integration = Integration() if power_every is None else Integration(power_every=power_every)
    vehicles = [SimVehicle("generic-1500", sysid=i + 1, seed=i, integration=integration) for i in range(n_vehicles)]
    pilots = [ScenarioPilot(v, STEPS) for v in vehicles]
    runner = Runner(vehicles, pacing=Pacing("lockstep"), pilots=pilots, duration_s=sim_s)
    try:
        if faces_on:
            for v in vehicles:
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                s.bind(("127.0.0.1", 0))
                sinks.append(s)
                faces.append(MavlinkFace(v, [f"udpout:127.0.0.1:{s.getsockname()[1]}"],
                                         rng=np.random.default_rng(v.sysid), clock=runner.sim_clock))
            runner.faces.extend(faces)
        t0 = time.perf_counter()
        runner.run()
        wall = time.perf_counter() - t0
    finally:
        for f in faces:
            f.close()
        for s in sinks:
            s.close()
    return runner.t_s / wall, wall


def rotor_model_per_call_us(profile_name: str = "generic-1500") -> tuple[float, float]:
    """(maneuver_power on one sample, rotor_power on an 8 x n block), microseconds per call."""
    import timeit

    from powersvc.core import rotor_model as rm
    from powersvc.core.profile import load_profile
    from powersvc.core.rotation import quat_to_dcm

    p = load_profile(profile_name)
    kin = rm.KinematicState(np.array([[3.0, 1.0, -0.5]]), np.array([[0.2, 0.1, 0.3]]),
                            quat_to_dcm(np.array([0.99, 0.05, -0.03, 0.1]))[None], np.array([[0.1, 0.0, 0.05]]),
                            np.array([[0.0, 0.2, 0.0]]), np.array([5.0]), np.array([500.0]), None)
    n_rot = p.n_rotors
    block = (np.full((8, n_rot), 5.0), np.full((8, n_rot), 400.0), 1.2,
             rm.RotorInflow(np.ones((8, n_rot)), np.full((8, n_rot), 0.1)), np.full(8, 3.0), np.zeros((8, n_rot)))
    calls = 2000
    mp = min(timeit.repeat(lambda: rm.maneuver_power(p, kin), number=calls, repeat=5)) / calls
    rp = min(timeit.repeat(lambda: rm.rotor_power(p, *block), number=calls, repeat=5)) / calls
    return mp * 1e6, rp * 1e6


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--sim-s", type=float, default=40.0)
    ap.add_argument("--vehicles", type=int, nargs="+", default=[1, 10])
    ap.add_argument("--no-faces", action="store_true", help="physics + control only")
    ap.add_argument("--rotor-model", action="store_true", help="also time the shared rotor model per call")
    ap.add_argument("--power-every", type=int, default=None,
                    help="physics steps per power/battery block (default sim.dynamics.DEFAULT_POWER_EVERY = 8)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    warnings.simplefilter("ignore", RuntimeWarning)
    print(f"powersim lockstep, generic-1500, {args.sim_s:.0f} s simulated, median of {args.runs} runs, "
          f"faces {'off' if args.no_faces else 'on (default streams)'}, power_every {args.power_every or 'default (8)'}")
    for n in args.vehicles:
        rtfs = [one_run(n, args.sim_s, not args.no_faces, args.power_every)[0] for _ in range(args.runs)]
        med = statistics.median(rtfs)
        print(f"  {n:3d} vehicle(s): RTF {med:7.1f} x real time  ({med * n:7.1f} vehicle-s per s; "
              f"runs {', '.join(f'{r:.1f}' for r in rtfs)})")
    if args.rotor_model:
        mp_us, rp_us = rotor_model_per_call_us()
        print(f"  rotor model (generic-1500): maneuver_power 1 sample {mp_us:.1f} us/call, "
              f"rotor_power 8-step block {rp_us:.1f} us/call")
    return 0


if __name__ == "__main__":
    sys.exit(main())


__all__ = [
    "STEPS", "one_run", "rotor_model_per_call_us", "main"
]
