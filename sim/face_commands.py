"""Commands of the simulator's MAVLink face: COMMAND_LONG / COMMAND_INT (arm, takeoff, modes, mission start,
message intervals, ...), SET_MODE and the offboard setpoint stream (SET_POSITION_TARGET_LOCAL_NED) with PX4's
offboard-loss check (COM_OF_LOSS_T), answered through the :class:`sim.api.VehicleLike` API."""
from __future__ import annotations

import logging
import math
from typing import Callable

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from sim.api import CommandResult, FlightMode, SupportsSetMode, SupportsSetSpeed, VehicleLike, VehicleSnapshot
from sim.params import PX4_PARAMS
from sim.px4_modes import (PX4_MAIN_AUTO, PX4_MAIN_MANUAL, PX4_MAIN_OFFBOARD, PX4_MAIN_POSCTL, PX4_SUB_AUTO_LAND,
                           PX4_SUB_AUTO_LOITER, PX4_SUB_AUTO_MISSION, PX4_SUB_AUTO_RTL, PX4_SUB_AUTO_TAKEOFF,
                           PX4_UNSIMULATED_AUTO, PX4_UNSIMULATED_MAIN, split_custom_mode)
from sim.telemetry_streams import MESSAGE_NAMES, US_PER_S, StreamSchedule, TelemetryEncoder

log = logging.getLogger(__name__)

#: MAV_CMD_COMPONENT_ARM_DISARM param2 magic that forces a disarm (common.xml).
ARM_FORCE_MAGIC = 21196
#: PX4 COM_OF_LOSS_T default: offboard setpoints older than this are "lost".
DEFAULT_OFFBOARD_LOSS_S = float(PX4_PARAMS["COM_OF_LOSS_T"].default)
#: SET_POSITION_TARGET_LOCAL_NED.type_mask bits (common.xml POSITION_TARGET_TYPEMASK).
_TM_POS = 0b111
_TM_VEL = 0b111000
_TM_YAW = 1 << 10


class CommandServer:
    """Answers the commands and setpoints of one vehicle's face.

    ``send(link, msg)`` replies on the link a command came from; ``snapshot()`` is the face's snapshot of this
    tick; ``stats`` the face's counters ("commands", "handler_errors"). Optional vehicle methods beyond
    sim.api.VehicleLike: sim.api.SupportsSetMode (POSCTL / MANUAL requests) and sim.api.SupportsSetSpeed
    (MAV_CMD_DO_CHANGE_SPEED).
    """

    def __init__(self, vehicle: VehicleLike, mav: mavlink2.MAVLink, send: Callable[[object, object], None], *,
                 schedule: StreamSchedule, encoder: TelemetryEncoder, snapshot: Callable[[], VehicleSnapshot],
                 stats: dict[str, int]):
        self.vehicle = vehicle
        self._mav = mav
        self._send = send
        self._schedule = schedule
        self._encoder = encoder
        self._snapshot = snapshot
        self.stats = stats
        self._last_setpoint_s = -math.inf
        self._offboard_lost_reported = False

    @property
    def _now(self) -> float:
        return self._encoder.now_s

    def restart_clock(self, now: float) -> None:
        """The simulation clock went back to ``now``: a setpoint time later than it is moved back too."""
        self._last_setpoint_s = min(self._last_setpoint_s, now)

    def on_command(self, link, msg) -> None:
        self.stats["commands"] += 1
        cmd = int(msg.command)
        is_int = msg.get_type() == "COMMAND_INT"
        p = [float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4)]
        if is_int:
            p += [float(msg.x), float(msg.y), float(msg.z)]
        else:
            p += [float(msg.param5), float(msg.param6), float(msg.param7)]
        frame = int(msg.frame) if is_int else None
        extra: list = []
        handler = self._COMMANDS.get(cmd)
        if handler is None:
            result = CommandResult.UNSUPPORTED
        else:
            try:
                result, extra = handler(self, p, frame)
                result = CommandResult(int(result))
            except Exception:  # noqa: BLE001 - a vehicle or decoding error answers FAILED, never escapes
                self.stats["handler_errors"] += 1
                log.exception("command %d failed", cmd)
                result, extra = CommandResult.FAILED, []
        self._send(link, self._mav.command_ack_encode(cmd, int(result), 0, 0, msg.get_srcSystem(),
                                                      msg.get_srcComponent()))
        for m in extra:
            self._send(link, m)

    @staticmethod
    def _is_int_like(v: float) -> bool:
        return math.isfinite(v) and float(v).is_integer()

    def _cmd_arm(self, p, frame):
        if p[0] == 1.0:
            return self.vehicle.arm(), []
        if p[0] == 0.0:
            return self.vehicle.disarm(force=(p[1] == ARM_FORCE_MAGIC)), []
        return CommandResult.DENIED, []

    def _takeoff_default_alt(self) -> float:
        alt = self.vehicle.params().get("MIS_TAKEOFF_ALT", PX4_PARAMS["MIS_TAKEOFF_ALT"].default)
        return float(alt)

    def _cmd_takeoff(self, p, frame):
        z = p[6]
        if not math.isfinite(z):
            alt_rel = self._takeoff_default_alt()
        elif frame in (mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            alt_rel = z
        else:  # COMMAND_LONG NAV_TAKEOFF param7 and global frames are AMSL
            alt_rel = z - self._snapshot().home_alt_amsl_m
        if not (math.isfinite(alt_rel) and alt_rel > 0):
            return CommandResult.DENIED, []
        return self.vehicle.takeoff(alt_rel), []

    def _cmd_set_mode(self, p, frame):
        base, main, sub = p[0], p[1], p[2] if math.isfinite(p[2]) else 0.0
        if not (self._is_int_like(base) and self._is_int_like(main) and self._is_int_like(sub)):
            return CommandResult.DENIED, []
        if not int(base) & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return CommandResult.DENIED, []  # only PX4 custom modes are understood
        return self._set_px4_mode(int(main), int(sub)), []

    def _set_px4_mode(self, main: int, sub: int) -> CommandResult:
        v = self.vehicle
        if main == PX4_MAIN_AUTO:
            actions = {PX4_SUB_AUTO_TAKEOFF: lambda: v.takeoff(self._takeoff_default_alt()),
                       PX4_SUB_AUTO_LOITER: v.hold, PX4_SUB_AUTO_MISSION: lambda: v.start_mission(None),
                       PX4_SUB_AUTO_RTL: v.return_to_launch, PX4_SUB_AUTO_LAND: v.land}
            if sub in actions:
                return actions[sub]()
            return CommandResult.UNSUPPORTED if sub in PX4_UNSIMULATED_AUTO else CommandResult.DENIED
        if main == PX4_MAIN_OFFBOARD:
            loss_s = float(v.params().get("COM_OF_LOSS_T", DEFAULT_OFFBOARD_LOSS_S))
            if self._now - self._last_setpoint_s > loss_s:
                # PX4 refuses OFFBOARD without a recent setpoint stream.
                return CommandResult.DENIED
            self._offboard_lost_reported = False
            return v.set_offboard(True)
        has_modes = isinstance(v, SupportsSetMode)
        if main == PX4_MAIN_POSCTL:
            return v.set_mode(FlightMode.POSCTL) if has_modes else v.hold()
        if main == PX4_MAIN_MANUAL:
            return v.set_mode(FlightMode.MANUAL) if has_modes else CommandResult.UNSUPPORTED
        return CommandResult.UNSUPPORTED if main in PX4_UNSIMULATED_MAIN else CommandResult.DENIED

    def on_set_mode(self, msg) -> None:
        if not msg.base_mode & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            log.warning("SET_MODE without CUSTOM_MODE_ENABLED ignored")
            return
        main, sub = split_custom_mode(msg.custom_mode)
        result = self._set_px4_mode(main, sub)
        if result != CommandResult.ACCEPTED:
            log.info("SET_MODE main %d sub %d: %s", main, sub, result.name)

    def _cmd_mission_start(self, p, frame):
        if not math.isfinite(p[0]):
            return self.vehicle.start_mission(None), []
        if not self._is_int_like(p[0]) or p[0] < 0:
            return CommandResult.DENIED, []
        return self.vehicle.start_mission(int(p[0])), []

    def _cmd_set_current(self, p, frame):
        if not self._is_int_like(p[0]) or p[0] < 0:
            return CommandResult.DENIED, []
        return self.vehicle.set_current_mission_item(int(p[0])), []

    def _cmd_request_message(self, p, frame):
        if not self._is_int_like(p[0]):
            return CommandResult.DENIED, []
        name = MESSAGE_NAMES.get(int(p[0]))
        if not self._schedule.known(name):
            return CommandResult.UNSUPPORTED, []
        return CommandResult.ACCEPTED, self._encoder.build(name, self._snapshot())

    def _cmd_set_interval(self, p, frame):
        if not self._is_int_like(p[0]) or not math.isfinite(p[1]):
            return CommandResult.DENIED, []
        name = MESSAGE_NAMES.get(int(p[0]))
        if not self._schedule.known(name):
            return CommandResult.UNSUPPORTED, []
        interval_us = p[1]
        if interval_us == -1:
            self._schedule.set_rate_hz(name, 0.0)
        elif interval_us == 0:
            self._schedule.set_rate_hz(name, None)
        elif interval_us > 0:
            self._schedule.set_rate_hz(name, US_PER_S / interval_us)
        else:
            return CommandResult.DENIED, []
        return CommandResult.ACCEPTED, []

    def _cmd_get_interval(self, p, frame):
        if not self._is_int_like(p[0]):
            return CommandResult.DENIED, []
        msg_id = int(p[0])
        hz = self._schedule.rates.get(MESSAGE_NAMES.get(msg_id, ""), None)
        # MESSAGE_INTERVAL: -1 = not sent, 0 = not available (common.xml).
        interval = 0 if hz is None else (-1 if hz <= 0 else int(round(US_PER_S / hz)))
        return CommandResult.ACCEPTED, [self._mav.message_interval_encode(msg_id, interval)]

    def _cmd_capabilities(self, p, frame):
        return CommandResult.ACCEPTED, self._encoder.build("AUTOPILOT_VERSION", self._snapshot())

    def _cmd_home(self, p, frame):
        return CommandResult.ACCEPTED, self._encoder.build("HOME_POSITION", self._snapshot())

    def _cmd_change_speed(self, p, frame):
        speed = p[1]
        if not math.isfinite(speed):
            return CommandResult.DENIED, []
        if speed in (-1.0, -2.0):
            return CommandResult.ACCEPTED, []  # "no change" / "return to default" markers
        if speed <= 0:
            return CommandResult.DENIED, []
        if not isinstance(self.vehicle, SupportsSetSpeed):
            return CommandResult.UNSUPPORTED, []
        return self.vehicle.set_speed(speed), []

    _COMMANDS: dict[int, Callable] = {
        mavlink2.MAV_CMD_COMPONENT_ARM_DISARM: _cmd_arm,
        mavlink2.MAV_CMD_NAV_TAKEOFF: _cmd_takeoff,
        mavlink2.MAV_CMD_NAV_LAND: lambda self, p, f: (self.vehicle.land(), []),
        mavlink2.MAV_CMD_NAV_RETURN_TO_LAUNCH: lambda self, p, f: (self.vehicle.return_to_launch(), []),
        mavlink2.MAV_CMD_DO_SET_MODE: _cmd_set_mode,
        mavlink2.MAV_CMD_MISSION_START: _cmd_mission_start,
        mavlink2.MAV_CMD_DO_SET_MISSION_CURRENT: _cmd_set_current,
        mavlink2.MAV_CMD_REQUEST_MESSAGE: _cmd_request_message,
        mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL: _cmd_set_interval,
        mavlink2.MAV_CMD_GET_MESSAGE_INTERVAL: _cmd_get_interval,
        mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: _cmd_capabilities,
        mavlink2.MAV_CMD_GET_HOME_POSITION: _cmd_home,
        mavlink2.MAV_CMD_DO_CHANGE_SPEED: _cmd_change_speed,
    }

    # ---- offboard -------------------------------------------------------------------------------------------
    def on_setpoint(self, msg) -> None:
        if msg.coordinate_frame != mavlink2.MAV_FRAME_LOCAL_NED:
            log.warning("SET_POSITION_TARGET_LOCAL_NED frame %d unsupported (only LOCAL_NED)", msg.coordinate_frame)
            return
        mask = int(msg.type_mask)
        pos = vel = yaw = None
        if mask & _TM_POS != _TM_POS:
            pos = (float(msg.x), float(msg.y), float(msg.z))
        if mask & _TM_VEL != _TM_VEL:
            vel = (float(msg.vx), float(msg.vy), float(msg.vz))
        if not mask & _TM_YAW and math.isfinite(msg.yaw):
            yaw = float(msg.yaw)
        if pos is not None and not all(map(math.isfinite, pos)):
            pos = None
        if vel is not None and not all(map(math.isfinite, vel)):
            vel = None
        if pos is None and vel is None:
            log.warning("offboard setpoint without a usable position or velocity ignored (mask 0x%x)", mask)
            return
        self.vehicle.offboard_setpoint(pos_ned_m=pos, vel_ned_m_s=vel, yaw_rad=yaw)
        self._last_setpoint_s = self._now

    def offboard_lost(self, snap: VehicleSnapshot) -> bool:
        """Whether the offboard setpoints stopped for longer than COM_OF_LOSS_T in OFFBOARD (reported once per
        loss: the face then warns and holds, PX4's failsafe COM_OBL_RC_ACT default without RC)."""
        if snap.mode != FlightMode.OFFBOARD or self._offboard_lost_reported:
            return False
        loss_s = float(self.vehicle.params().get("COM_OF_LOSS_T", DEFAULT_OFFBOARD_LOSS_S))
        if self._now - self._last_setpoint_s > loss_s:
            self._offboard_lost_reported = True
            return True
        return False


__all__ = ["CommandServer", "ARM_FORCE_MAGIC", "DEFAULT_OFFBOARD_LOSS_S"]
