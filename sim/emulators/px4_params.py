"""The PX4 parameters the emulator (:mod:`sim.emulators.px4`) serves over the MAVLink parameter protocol.

Each is a real PX4 name, with PX4's unit and type, and each value is true of the emulator:
either it is a field of :class:`sim.emulators.px4.EmulatorSettings` that the emulator flies by (a
PARAM_SET takes effect at once, as in PX4), or it describes the vehicle and, as in PX4,
would take effect only at a reboot, which the emulator never does (stored and reported).

On the wire (PX4's ``mavlink_parameters.cpp``): PARAM_VALUE carries ``param_count`` and
``param_index`` (the table below is alphabetical, as PX4's); a float parameter is
MAV_PARAM_TYPE_REAL32, an integer one MAV_PARAM_TYPE_INT32 sent byte-wise: its four
bytes in the float field, not the number cast to float (PX4 reports
MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE). Pure functions, no I/O.
"""

from __future__ import annotations

import dataclasses
import math
import struct
from dataclasses import dataclass

REAL32, INT32 = 9, 6  #: MAV_PARAM_TYPE_REAL32, MAV_PARAM_TYPE_INT32


@dataclass(frozen=True)
class Px4Param:
    """One parameter: its PX4 name and type, and where its value comes from."""

    name: str  #: the PX4 name (at most 16 characters, the width of param_id)
    param_type: int  #: :data:`REAL32` or :data:`INT32`
    field: str | None  #: the EmulatorSettings field it starts from; None: ``fixed``
    live: bool  #: a PARAM_SET changes the field now (else stored and reported only, as until a PX4 reboot)
    doc: str
    scale: float = 1.0  #: parameter = field * scale (MC_YAWRATE_MAX is deg/s, the field rad/s)
    fixed: int = 0  #: the value when ``field`` is None
    int_range: tuple[int, int] = (0, 0)  #: accepted values of a stored-only INT32 parameter


#: alphabetical, as PX4 sends its table; the position is ``param_index``
PARAMS: tuple[Px4Param, ...] = (
    Px4Param("COM_OF_LOSS_T", REAL32, "offboard_loss_timeout_s", True,
             "offboard loss timeout (s): no setpoint this long in OFFBOARD -> Hold"),
    Px4Param("MAV_SYS_ID", INT32, "sysid", False, "MAVLink system id (PX4 applies it at a reboot)",
             int_range=(1, 250)),
    Px4Param("MC_YAWRATE_MAX", REAL32, "max_yaw_rate_rad_s", True, "yaw rate limit (deg/s)",
             scale=180.0 / math.pi),
    Px4Param("MIS_TAKEOFF_ALT", REAL32, "takeoff_altitude_m", True,
             "take-off altitude of MAV_CMD_NAV_TAKEOFF without one (m above the ground)"),
    Px4Param("MPC_LAND_SPEED", REAL32, "land_speed_m_s", True, "descent speed of LAND (m/s)"),
    Px4Param("MPC_TKO_SPEED", REAL32, "takeoff_speed_m_s", True, "climb speed of TAKEOFF (m/s)"),
    Px4Param("MPC_XY_VEL_MAX", REAL32, "max_speed_m_s", True, "horizontal speed limit (m/s)"),
    Px4Param("MPC_Z_VEL_MAX_DN", REAL32, "max_descent_speed_m_s", True, "descent speed limit (m/s)"),
    Px4Param("MPC_Z_VEL_MAX_UP", REAL32, "max_climb_speed_m_s", True, "climb speed limit (m/s)"),
    Px4Param("SYS_AUTOSTART", INT32, None, False,
             "airframe: 4001, PX4's generic quadcopter (PX4 applies it at a reboot)",
             fixed=4001, int_range=(0, 9_999_999)),
)
INDEX: dict[str, int] = {p.name: i for i, p in enumerate(PARAMS)}  #: name -> param_index


def initial_values(settings) -> dict[str, float | int]:
    """Every parameter's value for these settings (REAL32 rounded to float32, as sent)."""
    out: dict[str, float | int] = {}
    for p in PARAMS:
        if p.field is None:
            out[p.name] = p.fixed
        elif p.param_type == INT32:
            out[p.name] = int(getattr(settings, p.field))
        else:
            out[p.name] = _f32(getattr(settings, p.field) * p.scale)
    return out


def to_wire(p: Px4Param, value: float | int) -> float:
    """The float of PARAM_VALUE's ``param_value`` (an INT32's bytes, byte-wise)."""
    if p.param_type == INT32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def from_wire(p: Px4Param, wire: float) -> float | int:
    """The value a PARAM_SET's ``param_value`` float carries for ``p``."""
    if p.param_type == INT32:
        return struct.unpack("<i", struct.pack("<f", wire))[0]
    return _f32(wire)


def accept(p: Px4Param, value: float | int, settings):
    """Validate a new value: the settings to fly by (changed when ``p`` is live), or
    ValueError (a stored-only integer out of its range, or a live value the settings
    refuse; :class:`sim.emulators.px4.InvalidEmulatorSettings` is a ValueError)."""
    if p.param_type == INT32:
        lo, hi = p.int_range
        if not lo <= int(value) <= hi:
            raise ValueError(f"{p.name}: must be {lo}-{hi}; got {value}")
    if not p.live:
        return settings
    field_value = float(value) / p.scale if p.param_type == REAL32 else int(value)
    return dataclasses.replace(settings, **{p.field: field_value})  # validated by __post_init__


def _f32(x: float) -> float:
    try:
        return struct.unpack("<f", struct.pack("<f", x))[0]
    except OverflowError:  # beyond float32: what a float32 field would hold
        return math.copysign(math.inf, x)
