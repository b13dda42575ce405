"""Real-time factor of the simulator in lockstep (as fast as possible) with the MAVLink face's default
streams, for 1 and for 10 vehicles in one process; median of a few runs.

    .venv/bin/python benchmarks/sim_speed.py [--runs 3] [--sim-s 40] [--vehicles 1 10]

Each vehicle flies takeoff -> goto -> hover through the scenario pilot; its face sends its default
streams to a loopback UDP socket that nobody reads (so encoding and sending are paid, no client needed).
RTF = simulated seconds / wall seconds for the whole swarm (every vehicle advances by the simulated time).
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

from sim.runner import Runner  # noqa: E402
from sim.scenario import ScenarioPilot, _check_steps  # noqa: E402
from sim.vehicle import SimVehicle  # noqa: E402

STEPS = _check_steps([
    {"takeoff": {"alt_m": 10.0}},
    {"goto": {"north_m": 60.0, "east_m": 0.0, "alt_m": 10.0, "speed_m_s": 8.0}},
    {"hover": {"s": 1e6}},
], "benchmark")


def one_run(n_vehicles: int, sim_s: float, faces_on: bool = True, power_every: int | None = None) -> tuple[float, float]:
    from sim.mavlink_face import MavlinkFace

    sinks, faces = [], []
    kw = {} if power_every is None else {"power_every": power_every}
    vehicles = [SimVehicle("generic-1500", sysid=i + 1, seed=i, **kw) for i in range(n_vehicles)]
    pilots = [ScenarioPilot(v, STEPS) for v in vehicles]
    runner = Runner(vehicles, mode="lockstep", pilots=pilots, duration_s=sim_s)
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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--sim-s", type=float, default=40.0)
    ap.add_argument("--vehicles", type=int, nargs="+", default=[1, 10])
    ap.add_argument("--no-faces", action="store_true", help="physics + control only")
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
    return 0


if __name__ == "__main__":
    sys.exit(main())
