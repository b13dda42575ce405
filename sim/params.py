"""MAVLink parameter protocol of the simulator's MAVLink face, with PX4 parameter names.

The values live in the vehicle (``VehicleLike.params()`` / ``set_param()``); this module only knows the
PX4 names, their MAVLink types and the wire encoding. PX4 sends integer parameters "bytewise": the int32
bits are carried unchanged in the float field of PARAM_VALUE / PARAM_SET
(MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE, announced in AUTOPILOT_VERSION).
"""
from __future__ import annotations

import logging
import math
import struct
from dataclasses import dataclass
from typing import Callable

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

log = logging.getLogger(__name__)

REAL32 = mavlink2.MAV_PARAM_TYPE_REAL32
INT32 = mavlink2.MAV_PARAM_TYPE_INT32
#: MAVLink param_id is a 16-byte char array (common.xml PARAM_VALUE.param_id).
PARAM_ID_LEN = 16
_INT_TYPES = frozenset({
    mavlink2.MAV_PARAM_TYPE_UINT8, mavlink2.MAV_PARAM_TYPE_INT8, mavlink2.MAV_PARAM_TYPE_UINT16,
    mavlink2.MAV_PARAM_TYPE_INT16, mavlink2.MAV_PARAM_TYPE_UINT32, mavlink2.MAV_PARAM_TYPE_INT32,
})


@dataclass(frozen=True)
class ParamSpec:
    name: str
    mav_type: int
    default: float
    unit: str
    description: str


#: PX4 parameters the simulator understands, with PX4's defaults (PX4 v1.15 parameter reference,
#: docs.px4.io/main/en/advanced_config/parameter_reference.html). A vehicle may expose more; unknown names
#: are sent as REAL32.
PX4_PARAMS: dict[str, ParamSpec] = {p.name: p for p in (
    ParamSpec("MIS_TAKEOFF_ALT", REAL32, 2.5, "m", "Takeoff altitude above home"),
    ParamSpec("RTL_RETURN_ALT", REAL32, 60.0, "m", "Return altitude above home"),
    ParamSpec("RTL_DESCEND_ALT", REAL32, 30.0, "m", "Altitude to descend to at home before landing"),
    ParamSpec("MPC_XY_CRUISE", REAL32, 5.0, "m/s", "Horizontal cruise speed in AUTO modes"),
    ParamSpec("MPC_XY_VEL_MAX", REAL32, 12.0, "m/s", "Maximum horizontal velocity"),
    ParamSpec("MPC_Z_VEL_MAX_UP", REAL32, 3.0, "m/s", "Maximum ascent velocity"),
    ParamSpec("MPC_Z_VEL_MAX_DN", REAL32, 1.5, "m/s", "Maximum descent velocity"),
    ParamSpec("MPC_LAND_SPEED", REAL32, 0.7, "m/s", "Landing descent speed"),
    ParamSpec("BAT1_N_CELLS", INT32, 4, "", "Number of cells in series"),
    ParamSpec("BAT1_CAPACITY", REAL32, -1.0, "mAh", "Battery capacity (-1 = not configured)"),
    ParamSpec("BAT1_V_EMPTY", REAL32, 3.6, "V", "Empty cell voltage"),
    ParamSpec("BAT1_V_CHARGED", REAL32, 4.05, "V", "Full cell voltage"),
    ParamSpec("COM_LOW_BAT_ACT", INT32, 0, "", "Low battery action: 0 warn, 2 land, 3 RTL/land"),
    ParamSpec("COM_OF_LOSS_T", REAL32, 1.0, "s", "Offboard signal loss timeout"),
)}


def param_type(name: str) -> int:
    spec = PX4_PARAMS.get(name)
    return spec.mav_type if spec is not None else REAL32


def encode_value(value: float, mav_type: int) -> float:
    """Value -> the float carried in PARAM_VALUE.param_value (PX4 bytewise encoding for ints)."""
    if mav_type in _INT_TYPES:
        return struct.unpack("<f", struct.pack("<i", int(round(value))))[0]
    return float(value)


def decode_value(wire: float, mav_type: int) -> float:
    """PARAM_SET.param_value with its param_type -> the numeric value (inverse of :func:`encode_value`)."""
    if mav_type in _INT_TYPES:
        return float(struct.unpack("<i", struct.pack("<f", wire))[0])
    return float(wire)


def _name(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return str(raw).split("\x00", 1)[0]


class ParamServer:
    """Answers PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET for one vehicle.

    ``send(link, msg)`` sends a message on the link the request came from.
    """

    def __init__(self, vehicle, mav: mavlink2.MAVLink, send: Callable[[object, object], None]):
        self._vehicle = vehicle
        self._mav = mav
        self._send = send

    def _table(self) -> tuple[list[str], dict[str, float]]:
        values = dict(self._vehicle.params())
        # A stable index order: PX4 also orders its parameters by name.
        names = sorted(n for n in values if len(n) <= PARAM_ID_LEN)
        return names, values

    def _value_msg(self, name: str, value: float, index: int, count: int):
        t = param_type(name)
        return self._mav.param_value_encode(name.encode("ascii"), encode_value(value, t), t, count, index)

    def handle(self, link, msg) -> bool:
        """Handle a parameter message; returns False when it is not one."""
        mtype = msg.get_type()
        if mtype == "PARAM_REQUEST_LIST":
            names, values = self._table()
            for i, n in enumerate(names):
                self._send(link, self._value_msg(n, values[n], i, len(names)))
            return True
        if mtype == "PARAM_REQUEST_READ":
            names, values = self._table()
            if msg.param_index >= 0:
                if msg.param_index >= len(names):
                    log.warning("PARAM_REQUEST_READ index %d out of range (%d params)", msg.param_index, len(names))
                    return True
                name = names[msg.param_index]
            else:
                name = _name(msg.param_id)
                if name not in values:
                    log.warning("PARAM_REQUEST_READ unknown parameter %r", name)
                    return True
            self._send(link, self._value_msg(name, values[name], names.index(name), len(names)))
            return True
        if mtype == "PARAM_SET":
            name = _name(msg.param_id)
            names, values = self._table()
            if name not in values:
                # PX4 ignores unknown names (the client times out); we log it.
                log.warning("PARAM_SET unknown parameter %r", name)
                return True
            value = decode_value(msg.param_value, msg.param_type)
            if not math.isfinite(value):
                log.warning("PARAM_SET %s rejected: non-finite value", name)
            elif not self._vehicle.set_param(name, value):
                log.warning("PARAM_SET %s=%r rejected by the vehicle", name, value)
            names, values = self._table()
            # Echo the value now in effect (the old one when rejected), as PX4 does.
            self._send(link, self._value_msg(name, values[name], names.index(name), len(names)))
            return True
        return False


__all__ = [
    "REAL32", "INT32", "PARAM_ID_LEN", "ParamSpec", "PX4_PARAMS", "param_type", "encode_value", "decode_value",
    "ParamServer"
]
