"""A small kinematic test double implementing sim.api.VehicleLike, for MAVLink protocol tests only.

First-order position tracking towards a target (no dynamics, no power physics: the battery drains at a fixed
current). It follows the commander semantics the MAVLink face relies on: takeoff -> hold, missions that emit
"reached" events, RTL, land -> auto-disarm, offboard setpoints.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from sim.api import (BatteryTruth, CommandResult, FlightMode, LandedState, MissionItem, VehicleSnapshot)
from sim.params import PX4_PARAMS

HOME = (47.397742, 8.545594, 488.0)
NAV_COMMANDS = {16, 17, 19, 20, 21, 22}
#: Time constant of the first-order position tracking (s).
TRACK_TAU_S = 0.5
PACK_CAPACITY_AH = 5.0
N_CELLS = 4
CELL_FULL_V, CELL_EMPTY_V = 4.2, 3.3
HOVER_CURRENT_A, IDLE_CURRENT_A = 12.0, 0.5
HOVER_ROTOR_RAD_S = 800.0


class FakeVehicle:
    def __init__(self, sysid: int = 1, n_motors: int = 4):
        self.sysid = sysid
        self.n_motors = n_motors
        self.t_s = 0.0
        self.pos = np.zeros(3)
        self.vel = np.zeros(3)
        self.armed = False
        self.mode = FlightMode.MANUAL
        self.landed = LandedState.ON_GROUND
        self.target = np.zeros(3)
        self.speed_m_s = float(PX4_PARAMS["MPC_XY_CRUISE"].default)
        self._params = {n: float(s.default) for n, s in PX4_PARAMS.items()}
        self._mission: tuple[MissionItem, ...] = ()
        self.mission_current = 0
        self._hold_until: float | None = None
        self._events: list[tuple[int, str]] = []
        self._sp_pos = None
        self._sp_vel = None
        self.consumed_ah = 0.0
        self.consumed_wh = 0.0
        self.calls: list[str] = []

    # ---- commands -------------------------------------------------------------------------------------------
    def arm(self):
        self.calls.append("arm")
        if self.armed:
            return CommandResult.ACCEPTED
        self.armed = True
        self.mode = FlightMode.POSCTL if self.mode == FlightMode.MANUAL else self.mode
        self._events.append((6, "Armed by external command"))
        return CommandResult.ACCEPTED

    def disarm(self, force: bool = False):
        self.calls.append(f"disarm(force={force})")
        if self.landed != LandedState.ON_GROUND and not force:
            return CommandResult.DENIED
        self.armed = False
        self.mode = FlightMode.MANUAL
        return CommandResult.ACCEPTED

    def takeoff(self, alt_rel_m=None):
        self.calls.append(f"takeoff({alt_rel_m})")
        if not self.armed:
            return CommandResult.DENIED
        alt = self._params["MIS_TAKEOFF_ALT"] if alt_rel_m is None else float(alt_rel_m)
        self.target = np.array([self.pos[0], self.pos[1], -alt])
        self.mode = FlightMode.TAKEOFF
        self.landed = LandedState.TAKEOFF
        return CommandResult.ACCEPTED

    def land(self):
        self.calls.append("land")
        if not self.armed:
            return CommandResult.DENIED
        self.mode = FlightMode.LAND
        self.target = np.array([self.pos[0], self.pos[1], 0.0])
        return CommandResult.ACCEPTED

    def return_to_launch(self):
        if not self.armed:
            return CommandResult.DENIED
        self.mode = FlightMode.RTL
        return CommandResult.ACCEPTED

    def hold(self):
        self.calls.append("hold")
        if not self.armed:
            return CommandResult.DENIED
        self.mode = FlightMode.HOLD
        self.target = self.pos.copy()
        return CommandResult.ACCEPTED

    def start_mission(self, seq=None):
        self.calls.append(f"start_mission({seq})")
        if not self._mission or not self.armed:
            return CommandResult.DENIED
        if seq is not None:
            self.mission_current = int(seq)
        self.mode = FlightMode.MISSION
        self._hold_until = None
        return CommandResult.ACCEPTED

    def set_mission(self, items: Sequence[MissionItem]) -> None:
        self._mission = tuple(items)
        self.mission_current = 0

    def mission(self):
        return self._mission

    def set_current_mission_item(self, seq: int):
        if not 0 <= seq < len(self._mission):
            return CommandResult.DENIED
        self.mission_current = seq
        return CommandResult.ACCEPTED

    def set_offboard(self, enable: bool):
        self.calls.append(f"set_offboard({enable})")
        if enable:
            self.mode = FlightMode.OFFBOARD
        elif self.mode == FlightMode.OFFBOARD:
            self.hold()
        return CommandResult.ACCEPTED

    def offboard_setpoint(self, pos_ned_m=None, vel_ned_m_s=None, yaw_rad=None) -> None:
        self._sp_pos = None if pos_ned_m is None else np.asarray(pos_ned_m, dtype=float)
        self._sp_vel = None if vel_ned_m_s is None else np.asarray(vel_ned_m_s, dtype=float)

    def set_speed(self, speed_m_s: float):
        self.speed_m_s = float(speed_m_s)
        return CommandResult.ACCEPTED

    def set_param(self, name: str, value: float) -> bool:
        if name not in self._params:
            return False
        if name == "BAT1_N_CELLS" and not (1 <= value <= 16):
            return False
        self._params[name] = float(value)
        return True

    def params(self):
        return dict(self._params)

    def pop_events(self):
        ev, self._events = self._events, []
        return ev

    # ---- physics (kinematic) --------------------------------------------------------------------------------
    def _in_air(self) -> bool:
        return self.landed in (LandedState.IN_AIR, LandedState.TAKEOFF, LandedState.LANDING)

    def _mission_step(self) -> None:
        while self.mission_current < len(self._mission):
            item = self._mission[self.mission_current]
            if item.command == 178:
                if math.isfinite(item.speed_m_s):
                    self.speed_m_s = item.speed_m_s
                self._reached()
                continue
            if item.command not in NAV_COMMANDS:
                self._events.append((4, f"mission item {item.seq}: command {item.command} skipped"))
                self._reached()
                continue
            n = item.north_m if math.isfinite(item.north_m) else self.pos[0]
            e = item.east_m if math.isfinite(item.east_m) else self.pos[1]
            d = -item.alt_rel_m if math.isfinite(item.alt_rel_m) else self.pos[2]
            if item.command == 21:
                d = 0.0
            self.target = np.array([n, e, d])
            if np.linalg.norm(self.target - self.pos) > max(item.acceptance_radius_m, 0.3):
                return
            if item.hold_s > 0:
                if self._hold_until is None:
                    self._hold_until = self.t_s + item.hold_s
                if self.t_s < self._hold_until:
                    return
            self._hold_until = None
            self._reached()
        # Mission done: PX4 loiters at the last position.
        self.mode = FlightMode.HOLD
        self.target = self.pos.copy()

    def _reached(self) -> None:
        self._events.append((-1, str(self.mission_current)))
        if self.mission_current < len(self._mission) - 1:
            self.mission_current += 1
        else:
            self.mission_current = len(self._mission)  # past the end: finished

    def step(self, dt_s: float) -> None:
        self.t_s += dt_s
        if self.armed and self.mode == FlightMode.MISSION:
            self._mission_step()
            self.mission_current = min(self.mission_current, max(len(self._mission) - 1, 0))
        if self.mode == FlightMode.OFFBOARD and self._sp_pos is not None:
            self.target = self._sp_pos
        if self.mode == FlightMode.RTL:
            self.target = np.array([0.0, 0.0, self.pos[2]])
            if math.hypot(self.pos[0], self.pos[1]) < 0.5:
                self.mode = FlightMode.LAND
                self.target = np.array([0.0, 0.0, 0.0])
        if self.armed and (self._in_air() or self.mode == FlightMode.TAKEOFF):
            if self.mode == FlightMode.OFFBOARD and self._sp_pos is None and self._sp_vel is not None:
                vel = self._sp_vel.copy()
            else:
                vel = (self.target - self.pos) / TRACK_TAU_S
                h = np.linalg.norm(vel[:2])
                if h > self.speed_m_s:
                    vel[:2] *= self.speed_m_s / h
                vel[2] = np.clip(vel[2], -3.0, 1.5)
            self.vel = vel
            self.pos = self.pos + vel * dt_s
            if self.pos[2] > 0:
                self.pos[2] = 0.0
        else:
            self.vel = np.zeros(3)
        if self.mode == FlightMode.TAKEOFF and abs(self.pos[2] - self.target[2]) < 0.1:
            self.landed = LandedState.IN_AIR
            self.mode = FlightMode.HOLD
        if self.mode == FlightMode.LAND and self.pos[2] > -0.05:
            self.landed = LandedState.ON_GROUND
            self.armed = False  # PX4 auto-disarms after landing
            self._events.append((6, "Landing detected"))
            self.mode = FlightMode.MANUAL
        elif self.mode == FlightMode.LAND:
            self.landed = LandedState.LANDING
        i = self._current()
        self.consumed_ah += i * dt_s / 3600.0
        self.consumed_wh += i * self._voltage() * dt_s / 3600.0

    def _current(self) -> float:
        if not self.armed:
            return 0.0
        return HOVER_CURRENT_A if self._in_air() else IDLE_CURRENT_A

    def _soc(self) -> float:
        return max(0.0, 1.0 - self.consumed_ah / PACK_CAPACITY_AH)

    def _voltage(self) -> float:
        return N_CELLS * (CELL_EMPTY_V + (CELL_FULL_V - CELL_EMPTY_V) * self._soc())

    def snapshot(self) -> VehicleSnapshot:
        flying = self.armed and self._in_air()
        n = self.n_motors
        rotor = HOVER_ROTOR_RAD_S if flying else (200.0 if self.armed else 0.0)
        i_motor = self._current() / n
        soc = self._soc()
        bat = BatteryTruth(voltage_v=self._voltage(), current_a=self._current(), ocv_v=self._voltage(), soc=soc,
                           v_rc_v=0.0, consumed_ah=self.consumed_ah, consumed_wh=self.consumed_wh,
                           remaining=soc, cutoff_reached=soc <= 0.0)
        return VehicleSnapshot(
            t_s=self.t_s, sysid=self.sysid, armed=self.armed, mode=self.mode, landed_state=self.landed,
            pos_ned_m=tuple(self.pos), vel_ned_m_s=tuple(self.vel), acc_ned_m_s2=(0.0, 0.0, 0.0),
            q_wxyz=(1.0, 0.0, 0.0, 0.0), rates_frd_rad_s=(0.0, 0.0, 0.0),
            specific_force_frd_m_s2=(0.0, 0.0, -9.80665),
            rotor_speed_rad_s=(rotor,) * n, motor_current_a=(i_motor,) * n,
            motor_voltage_v=(self._voltage(),) * n, rotor_power_w=(i_motor * self._voltage(),) * n,
            motor_output=((0.5 if flying else 0.0),) * n, battery=bat,
            home_lat_deg=HOME[0], home_lon_deg=HOME[1], home_alt_amsl_m=HOME[2],
            mission_current=self.mission_current, mission_count=len(self._mission))
