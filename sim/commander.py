"""PX4-like commander and navigator: arming, modes, takeoff/hold/mission/RTL/land/offboard, the land
detector and the battery failsafe. It turns modes into :class:`sim.control.Setpoint` s for the
controller and records events as (MAV_SEVERITY, text); mission items reached are (-1, str(seq)).

Behaviour follows PX4 v1.15 (docs.px4.io, "Flight modes", "Safety/failsafes", parameter reference):

* arm: refused when the battery is at its cutoff or at the emergency level, or when not on the ground;
  disarm only on the ground unless forced; auto-disarm 2 s after a detected landing (COM_DISARM_LAND)
  and 10 s after arming without taking off (COM_DISARM_PRFLT).
* takeoff: climb at MPC_TKO_SPEED to MIS_TAKEOFF_ALT (or the given altitude) above home, then HOLD.
* hold: loiter at the current point (on the ground: stay there).
* mission: NAV_WAYPOINT (acceptance radius, hold time), TAKEOFF, LAND, RTL, LOITER_TIME, LOITER_UNLIM,
  DO_CHANGE_SPEED; unsupported items are skipped with a warning; after the last item HOLD.
* RTL: climb to RTL_RETURN_ALT (if lower), fly home at MPC_XY_CRUISE, land.
* land: descend at MPC_Z_VEL_MAX_DN above MPC_LAND_ALT1, blending to MPC_LAND_SPEED at MPC_LAND_ALT2
  and below; touchdown when the gear carries the vehicle for LAND_DETECT_S.
* offboard: position and/or velocity setpoints; switching in needs a fresh setpoint; setpoints older than
  COM_OF_LOSS_T -> HOLD.
* battery: BAT_LOW_THR warns; BAT_CRIT_THR acts per COM_LOW_BAT_ACT (0 warn, 1 RTL, 2 land, 3 RTL);
  BAT_EMERGEN_THR or the voltage cutoff lands (unless COM_LOW_BAT_ACT is 0 and only the fraction, not
  the voltage, crossed: then a warning).
"""
from __future__ import annotations

import logging
import math
from typing import Sequence

from sim.api import CommandResult, FlightMode, LandedState, MissionItem

from .control import Setpoint

log = logging.getLogger(__name__)

# MAV_SEVERITY (common.xml)
SEV_EMERGENCY, SEV_ALERT, SEV_CRITICAL, SEV_ERROR, SEV_WARNING, SEV_NOTICE, SEV_INFO = 0, 1, 2, 3, 4, 5, 6
MISSION_REACHED = -1

# MAV_CMD ids (common.xml)
CMD_WAYPOINT, CMD_LOITER_UNLIM, CMD_LOITER_TIME, CMD_RTL, CMD_LAND, CMD_TAKEOFF, CMD_CHANGE_SPEED = 16, 17, 19, 20, 21, 22, 178

#: Parameters with the values this simulator uses (PX4 names; defaults from the task brief where it
#: differs from PX4: RTL_RETURN_ALT 30 m instead of 60 m, COM_OF_LOSS_T 0.5 s instead of 1 s).
DEFAULT_PARAMS: dict[str, float] = {
    "MIS_TAKEOFF_ALT": 2.5,
    "MPC_TKO_SPEED": 1.5,
    "RTL_RETURN_ALT": 30.0,
    "MPC_XY_CRUISE": 5.0,
    "MPC_XY_VEL_MAX": 12.0,
    "MPC_Z_VEL_MAX_UP": 3.0,
    "MPC_Z_VEL_MAX_DN": 1.5,
    "MPC_LAND_SPEED": 0.7,
    "MPC_LAND_ALT1": 10.0,
    "MPC_LAND_ALT2": 5.0,
    "NAV_ACC_RAD": 2.0,
    "NAV_MC_ALT_RAD": 0.8,
    "COM_LOW_BAT_ACT": 0.0,
    "COM_OF_LOSS_T": 0.5,
    "COM_DISARM_LAND": 2.0,
    "COM_DISARM_PRFLT": 10.0,
    "COM_SPOOLUP_TIME": 1.0,
    "MPC_TKO_RAMP_T": 3.0,
    "BAT_LOW_THR": 0.15,
    "BAT_CRIT_THR": 0.07,
    "BAT_EMERGEN_THR": 0.05,
}
#: The gear must carry the vehicle this long in LAND before a touchdown is declared (PX4 land detector
#: needs ~0.3 s of "maybe landed" + "landed" hysteresis).
LAND_DETECT_S = 0.5
#: Takeoff is complete within this height of the target (PX4 navigator uses NAV_MC_ALT_RAD-like margins).
TAKEOFF_DONE_M = 0.3
#: Height above which a vehicle taking off counts as in the air (MAV_LANDED_STATE_IN_AIR).
TAKEOFF_IN_AIR_M = 1.0


class Commander:
    def __init__(self, params: dict[str, float]):
        self.params = params
        self.mode = FlightMode.MANUAL
        self.armed = False
        self.landed_state = LandedState.ON_GROUND
        self.events: list[tuple[int, str]] = []
        self.sp = Setpoint()
        self.items: tuple[MissionItem, ...] = ()
        self.mission_current = 0
        self.cruise_speed: float | None = None   # DO_CHANGE_SPEED override
        self._phase = ""
        self._phase_t = 0.0
        self._target = (0.0, 0.0, 0.0)
        self._item_hold_until = None
        self._landed_since = None
        self.armed_since = None
        self._touchdown_t = None
        self._of_pos = None
        self._of_vel = None
        self._of_yaw = None
        self._of_t = -math.inf
        self._bat_level = 0  # 0 ok, 1 low, 2 critical, 3 emergency, 4 voltage cutoff
        self._flew = False
        self.t_s = 0.0
        self.pos = (0.0, 0.0, 0.0)
        self.on_ground = True
        self.takeoff_time_s: float | None = None
        self.landing_time_s: float | None = None
        self.reset_controller = False
        self.takeoff_ramp_start: float | None = None

    # ---------------------------------------------------------------------------------------- helpers
    def _event(self, severity: int, text: str) -> None:
        self.events.append((severity, text))
        log.info("[%.2f s] %s", self.t_s, text)

    def _p(self, name: str) -> float:
        return float(self.params[name])

    def _cruise(self) -> float:
        v = self.cruise_speed if self.cruise_speed is not None else self._p("MPC_XY_CRUISE")
        return min(v, self._p("MPC_XY_VEL_MAX"))

    def _in_air(self) -> bool:
        return self.landed_state in (LandedState.IN_AIR, LandedState.TAKEOFF, LandedState.LANDING)

    def _hold_here(self) -> None:
        n, e, d = self.pos
        self._target = (n, e, min(d, 0.0))

    # ---------------------------------------------------------------------------------------- commands
    def arm(self, battery_blocked: bool) -> CommandResult:
        if self.armed:
            return CommandResult.ACCEPTED
        if not self.on_ground:
            return CommandResult.DENIED
        if battery_blocked:
            self._event(SEV_CRITICAL, "Arming denied: battery at cutoff")
            return CommandResult.DENIED
        self.armed = True
        self.armed_since = self.t_s
        self._flew = False
        self._touchdown_t = None
        self.reset_controller = True
        if self.mode == FlightMode.MANUAL:
            self.mode = FlightMode.POSCTL
        self._hold_here()
        self._event(SEV_INFO, "Armed")
        return CommandResult.ACCEPTED

    def disarm(self, force: bool = False) -> CommandResult:
        if not self.armed:
            return CommandResult.ACCEPTED
        if self._in_air() and not force:
            return CommandResult.DENIED
        self._do_disarm("Disarmed" + (" (forced)" if force else ""))
        return CommandResult.ACCEPTED

    def _do_disarm(self, text: str) -> None:
        self.armed = False
        self.mode = FlightMode.MANUAL
        self._phase = ""
        self._event(SEV_INFO, text)

    def takeoff(self, alt_rel_m: float | None = None) -> CommandResult:
        if not self.armed:
            return CommandResult.DENIED
        alt = self._p("MIS_TAKEOFF_ALT") if alt_rel_m is None or not math.isfinite(alt_rel_m) else float(alt_rel_m)
        if alt <= 0:
            return CommandResult.DENIED
        self._start_takeoff(alt)
        self.mode = FlightMode.TAKEOFF
        return CommandResult.ACCEPTED

    def _start_takeoff(self, alt: float, north=None, east=None) -> None:
        n, e, _ = self.pos
        self._target = (n if north is None else north, e if east is None else east, -alt)
        self._phase = "takeoff"
        if not self._in_air():
            self.landed_state = LandedState.TAKEOFF
            self.takeoff_ramp_start = self.t_s
            self._event(SEV_INFO, f"Taking off to {alt:.1f} m")

    def land(self) -> CommandResult:
        if not self.armed:
            return CommandResult.DENIED
        self.mode = FlightMode.LAND
        self._start_land()
        return CommandResult.ACCEPTED

    def _start_land(self, north=None, east=None) -> None:
        n, e, d = self.pos
        self._target = (n if north is None else north, e if east is None else east, d)
        self._phase = "land_approach" if north is not None else "land"
        self._landed_since = None

    def return_to_launch(self) -> CommandResult:
        if not self.armed or not self._in_air():
            return CommandResult.DENIED
        self.mode = FlightMode.RTL
        self._start_rtl()
        return CommandResult.ACCEPTED

    def _start_rtl(self) -> None:
        n, e, d = self.pos
        self._phase = "rtl_climb"
        self._target = (n, e, min(d, -self._p("RTL_RETURN_ALT")))
        self._event(SEV_INFO, "RTL: climbing to return altitude" if -d < self._p("RTL_RETURN_ALT") else "RTL: returning home")

    def hold(self) -> CommandResult:
        self.mode = FlightMode.HOLD
        self._phase = "hold"
        self._hold_here()
        return CommandResult.ACCEPTED

    def set_mission(self, items: Sequence[MissionItem]) -> None:
        self.items = tuple(items)
        self.mission_current = 0
        if self.mode == FlightMode.MISSION:
            self.hold()

    def set_current_mission_item(self, seq: int) -> CommandResult:
        if not 0 <= seq < max(len(self.items), 1):
            return CommandResult.DENIED
        self.mission_current = int(seq)
        if self.mode == FlightMode.MISSION:
            self._start_item()
        return CommandResult.ACCEPTED

    def start_mission(self, seq: int | None = None) -> CommandResult:
        if not self.items:
            return CommandResult.DENIED
        if seq is not None:
            if not 0 <= seq < len(self.items):
                return CommandResult.DENIED
            self.mission_current = int(seq)
        if self.mission_current >= len(self.items):
            self.mission_current = 0
        self.mode = FlightMode.MISSION
        if self.armed:
            self._start_item()
        else:
            self._phase = "mission_wait_arm"
        return CommandResult.ACCEPTED

    def set_speed(self, speed_m_s: float) -> CommandResult:
        if not (math.isfinite(speed_m_s) and speed_m_s > 0):
            return CommandResult.DENIED
        self.cruise_speed = float(speed_m_s)
        return CommandResult.ACCEPTED

    def set_offboard(self, enable: bool) -> CommandResult:
        if not enable:
            if self.mode == FlightMode.OFFBOARD:
                self.hold()
            return CommandResult.ACCEPTED
        if not self.armed or self.t_s - self._of_t > self._p("COM_OF_LOSS_T"):
            # PX4 refuses OFFBOARD unless setpoints are already streaming.
            return CommandResult.DENIED
        self.mode = FlightMode.OFFBOARD
        self._phase = "offboard"
        return CommandResult.ACCEPTED

    def offboard_setpoint(self, pos_ned_m=None, vel_ned_m_s=None, yaw_rad=None) -> None:
        self._of_pos = None if pos_ned_m is None else tuple(float(x) for x in pos_ned_m)
        self._of_vel = None if vel_ned_m_s is None else tuple(float(x) for x in vel_ned_m_s)
        self._of_yaw = None if yaw_rad is None else float(yaw_rad)
        self._of_t = self.t_s

    # ---------------------------------------------------------------------------------------- mission
    def _item(self) -> MissionItem | None:
        return self.items[self.mission_current] if 0 <= self.mission_current < len(self.items) else None

    def _start_item(self) -> None:
        """Set up the current item (skipping DO items and unsupported ones)."""
        while True:
            it = self._item()
            if it is None:
                self._event(SEV_INFO, "Mission finished, loitering")
                self.mode = FlightMode.HOLD
                self._phase = "hold"
                # PX4 loiters at the last waypoint, not where the acceptance radius was entered.
                if self._target is None:
                    self._hold_here()
                return
            if it.command == CMD_CHANGE_SPEED:
                speed = it.params[1] if math.isfinite(it.params[1]) and it.params[1] > 0 else it.speed_m_s
                if math.isfinite(speed) and speed > 0:
                    self.cruise_speed = float(speed)
                # PX4's navigator reports every item it completes, DO items included (they complete at
                # once); MAVSDK's progress counts on it when its own DO_CHANGE_SPEED items come last.
                self.events.append((MISSION_REACHED, str(it.seq)))
                self.mission_current += 1
                continue
            if it.command not in (CMD_WAYPOINT, CMD_TAKEOFF, CMD_LAND, CMD_RTL, CMD_LOITER_TIME, CMD_LOITER_UNLIM):
                self._event(SEV_WARNING, f"Mission item {it.seq}: command {it.command} unsupported, skipped")
                self.mission_current += 1
                continue
            break
        n0, e0, d0 = self.pos
        n = it.north_m if math.isfinite(it.north_m) else n0
        e = it.east_m if math.isfinite(it.east_m) else e0
        alt = it.alt_rel_m if math.isfinite(it.alt_rel_m) else -d0
        self._item_hold_until = None
        if it.command == CMD_TAKEOFF or not self._in_air():
            # PX4: a mission started on the ground climbs first (to the item's or the takeoff altitude).
            alt_to = alt if it.command == CMD_TAKEOFF else max(self._p("MIS_TAKEOFF_ALT"), alt)
            self._start_takeoff(max(alt_to, 0.5))
            self._phase = "mission_takeoff"
            return
        if it.command == CMD_RTL:
            self._start_rtl()
            self._phase = "mission_rtl"
            return
        if it.command == CMD_LAND:
            self._target = (n, e, d0)
            self._phase = "mission_land_approach"
            return
        self._target = (n, e, -alt)
        self._phase = "mission_goto"

    def _item_reached(self) -> None:
        it = self._item()
        self.events.append((MISSION_REACHED, str(it.seq if it is not None else self.mission_current)))
        self.mission_current += 1
        self._start_item()

    # ---------------------------------------------------------------------------------------- update
    def update(self, t_s: float, pos, vel, on_ground: bool, battery_remaining: float, cutoff: bool) -> Setpoint:
        """Advance the state machine; returns the controller setpoint."""
        self.t_s = t_s
        self.pos = (pos[0], pos[1], pos[2])
        self.on_ground = on_ground
        self._battery_failsafe(battery_remaining, cutoff)
        self._land_detector(vel)
        if self.armed and self.mode == FlightMode.OFFBOARD and t_s - self._of_t > self._p("COM_OF_LOSS_T"):
            self._event(SEV_WARNING, "Failsafe: offboard setpoints lost, holding")
            self.hold()
        if self.armed and self._phase == "mission_wait_arm":
            self._start_item()
        sp = self._reset_setpoint()
        ph = self._phase
        tn, te, td = self._target
        dist_xy = math.hypot(tn - pos[0], te - pos[1])
        if ph in ("takeoff", "mission_takeoff"):
            self._takeoff_phase(sp, pos, td)
        elif ph in ("mission_goto",):
            self._mission_goto_phase(sp, t_s, pos, td, dist_xy)
        elif ph in ("rtl_climb", "mission_rtl"):
            self._rtl_climb_phase(sp, pos, td)
        elif ph == "rtl_return":
            self._rtl_return_phase(sp, vel, dist_xy)
        elif ph == "mission_land_approach":
            self._land_approach_phase(sp, dist_xy)
        if self._phase == "land" or ph == "land":
            self._land_descent(sp, pos)
        if self._phase == "offboard":
            self._offboard_setpoint(sp)
        else:
            sp.yaw_rad = None
        self._auto_disarm()
        return sp

    def _reset_setpoint(self) -> Setpoint:
        """The setpoint with this tick's speed limits, no velocity feed-forward, at the target position."""
        sp = self.sp
        sp.speed_xy_max = self._p("MPC_XY_VEL_MAX")
        sp.speed_up_max = self._p("MPC_Z_VEL_MAX_UP")
        sp.speed_dn_max = self._p("MPC_Z_VEL_MAX_DN")
        sp.vel_n = sp.vel_e = sp.vel_d = 0.0
        sp.speed_ff_floor = 0.0
        sp.pos_n, sp.pos_e, sp.pos_d = self._target
        return sp

    def _takeoff_phase(self, sp: Setpoint, pos, td: float) -> None:
        """Climb at MPC_TKO_SPEED; at the takeoff altitude hold (takeoff) or go on with the mission."""
        ph = self._phase
        sp.speed_up_max = min(self._p("MPC_TKO_SPEED"), sp.speed_up_max)
        if self._in_air() or self.landed_state == LandedState.TAKEOFF:
            if abs(pos[2] - td) < TAKEOFF_DONE_M:
                self.landed_state = LandedState.IN_AIR
                if ph == "takeoff":
                    self.mode = FlightMode.HOLD
                    self._phase = "hold"
                else:
                    self._item_reached()

    def _mission_goto_phase(self, sp: Setpoint, t_s: float, pos, td: float, dist_xy: float) -> None:
        """Fly to the mission item at its speed; inside the acceptance radius hold for its time (or loiter
        without limit), then the next item."""
        it = self._item()
        speed = it.speed_m_s if it is not None and math.isfinite(it.speed_m_s) and it.speed_m_s > 0 else self._cruise()
        sp.speed_xy_max = min(speed, self._p("MPC_XY_VEL_MAX"))
        acc_r = it.acceptance_radius_m if it is not None and it.acceptance_radius_m > 0 else self._p("NAV_ACC_RAD")
        if self._item_hold_until is None:
            if dist_xy <= acc_r and abs(pos[2] - td) <= self._p("NAV_MC_ALT_RAD"):
                hold_s = it.hold_s if it is not None else 0.0
                if it is not None and it.command == CMD_LOITER_TIME:
                    hold_s = max(hold_s, it.params[0])
                if it is not None and it.command == CMD_LOITER_UNLIM:
                    self.events.append((MISSION_REACHED, str(it.seq)))
                    self._phase = "mission_loiter_unlim"
                elif hold_s > 0:
                    self._item_hold_until = t_s + hold_s
                else:
                    self._item_reached()
        elif t_s >= self._item_hold_until:
            self._item_reached()

    def _rtl_climb_phase(self, sp: Setpoint, pos, td: float) -> None:
        """Climb in place to the return altitude, then return home."""
        sp.pos_n, sp.pos_e = pos[0], pos[1]
        self._target = (self._target[0], self._target[1], td)
        if pos[2] - td < self._p("NAV_MC_ALT_RAD"):
            self._phase = "rtl_return"
            self._target = (0.0, 0.0, td)

    def _rtl_return_phase(self, sp: Setpoint, vel, dist_xy: float) -> None:
        """Fly home at cruise speed; land once there and nearly still."""
        sp.speed_xy_max = self._cruise()
        if dist_xy <= self._p("NAV_ACC_RAD") * 0.5 and math.hypot(vel[0], vel[1]) < 0.5:
            self._event(SEV_INFO, "RTL: landing at home")
            self._start_land(0.0, 0.0)
            self._phase = "land"

    def _land_approach_phase(self, sp: Setpoint, dist_xy: float) -> None:
        """Fly to the mission's land item at cruise speed, then land."""
        sp.speed_xy_max = self._cruise()
        if dist_xy <= 0.5:
            self._phase = "land"
            self.mode = FlightMode.MISSION

    def _land_descent(self, sp: Setpoint, pos) -> None:
        """Descend at PX4's landing speed profile: MPC_Z_VEL_MAX_DN above MPC_LAND_ALT1, MPC_LAND_SPEED below
        MPC_LAND_ALT2, linear in between."""
        if self.landed_state != LandedState.ON_GROUND:
            self.landed_state = LandedState.LANDING
        h = -pos[2]
        alt1, alt2 = self._p("MPC_LAND_ALT1"), self._p("MPC_LAND_ALT2")
        v_fast, v_slow = self._p("MPC_Z_VEL_MAX_DN"), self._p("MPC_LAND_SPEED")
        if h >= alt1:
            v_dn = v_fast
        elif h <= alt2:
            v_dn = v_slow
        else:
            v_dn = v_slow + (v_fast - v_slow) * (h - alt2) / (alt1 - alt2)
        sp.pos_d = None
        sp.vel_d = v_dn
        sp.speed_dn_max = max(v_dn, sp.speed_dn_max)

    def _offboard_setpoint(self, sp: Setpoint) -> None:
        """The last offboard position / velocity / yaw setpoint (a velocity alone frees the position)."""
        if self._of_pos is not None:
            sp.pos_n, sp.pos_e, sp.pos_d = self._of_pos
        else:
            sp.pos_n = sp.pos_e = sp.pos_d = None
        if self._of_vel is not None:
            sp.vel_n, sp.vel_e, sp.vel_d = self._of_vel
            if self._of_pos is None:
                sp.pos_n = sp.pos_e = sp.pos_d = None
        if self._of_yaw is not None:
            sp.yaw_rad = self._of_yaw

    def _land_detector(self, vel) -> None:
        if not self.armed:
            self.landed_state = LandedState.ON_GROUND
            self._landed_since = None
            return
        if self.on_ground:
            if self._landed_since is None:
                self._landed_since = self.t_s
        else:
            self._landed_since = None
            if not self._flew:
                self._flew = True
                if self.takeoff_time_s is None:
                    self.takeoff_time_s = self.t_s
            if self.landed_state == LandedState.ON_GROUND:
                self.landed_state = LandedState.TAKEOFF if self._phase in ("takeoff", "mission_takeoff") else LandedState.IN_AIR
            elif self.landed_state == LandedState.TAKEOFF and -self.pos[2] > TAKEOFF_IN_AIR_M:
                self.landed_state = LandedState.IN_AIR
        if (self._phase == "land" and self._landed_since is not None
                and self.t_s - self._landed_since >= LAND_DETECT_S):
            self.landed_state = LandedState.ON_GROUND
            self._touchdown_t = self.t_s
            if self._flew:
                self.landing_time_s = self.t_s
            self._event(SEV_INFO, "Landing detected")
            if self.mode == FlightMode.MISSION:
                # A LAND item completes on touchdown.
                it = self._item()
                if it is not None:
                    self.events.append((MISSION_REACHED, str(it.seq)))
                    self.mission_current += 1
            self._phase = "landed"
            self._hold_here()

    @property
    def idle(self) -> bool:
        """Armed on the ground and not taking off: motors at idle speed, loops reset."""
        return self.armed and self.landed_state == LandedState.ON_GROUND and self._phase not in (
            "takeoff", "mission_takeoff")

    def _auto_disarm(self) -> None:
        if not self.armed:
            return
        if self._phase == "landed" and self._touchdown_t is not None and self.t_s - self._touchdown_t >= self._p("COM_DISARM_LAND"):
            self._do_disarm("Disarmed by landing")
            self._touchdown_t = None
        elif (self.idle and not self._flew and self.armed_since is not None
              and self.t_s - self.armed_since >= self._p("COM_DISARM_PRFLT")):
            self._do_disarm("Disarmed: no takeoff after arming")

    def _battery_failsafe(self, remaining: float, cutoff: bool) -> None:
        if not math.isfinite(remaining):
            return
        level = 0
        if remaining <= self._p("BAT_LOW_THR"):
            level = 1
        if remaining <= self._p("BAT_CRIT_THR"):
            level = 2
        if remaining <= self._p("BAT_EMERGEN_THR"):
            level = 3
        if cutoff:
            level = 4
        if level <= self._bat_level:
            return
        self._bat_level = level
        act = int(self._p("COM_LOW_BAT_ACT"))
        if level == 1:
            self._event(SEV_WARNING, f"Low battery level! {remaining * 100:.0f}% remaining, return advised")
            return
        if level == 2:
            self._event(SEV_CRITICAL, f"Critical battery level! {remaining * 100:.0f}% remaining")
            if act in (1, 3):
                self._failsafe_rtl()
            elif act == 2:
                self._failsafe_land()
            return
        if level == 3:
            self._event(SEV_ALERT, f"Dangerous battery level! {remaining * 100:.0f}% remaining, landing")
            if act != 0:
                self._failsafe_land()
            return
        self._event(SEV_EMERGENCY, "Battery cutoff voltage reached! Landing immediately")
        self._failsafe_land()

    def _failsafe_rtl(self) -> None:
        if self.armed and self._in_air() and self.mode not in (FlightMode.RTL, FlightMode.LAND):
            self.mode = FlightMode.RTL
            self._start_rtl()

    def _failsafe_land(self) -> None:
        if self.armed and self._in_air() and self.mode != FlightMode.LAND:
            self.mode = FlightMode.LAND
            self._start_land()
            self._phase = "land"


__all__ = [
    "SEV_EMERGENCY", "SEV_ALERT", "SEV_CRITICAL", "SEV_ERROR", "SEV_WARNING", "SEV_NOTICE", "SEV_INFO",
    "MISSION_REACHED", "CMD_WAYPOINT", "CMD_LOITER_UNLIM", "CMD_LOITER_TIME", "CMD_RTL", "CMD_LAND", "CMD_TAKEOFF",
    "CMD_CHANGE_SPEED", "DEFAULT_PARAMS", "LAND_DETECT_S", "TAKEOFF_DONE_M", "TAKEOFF_IN_AIR_M", "Commander"
]
