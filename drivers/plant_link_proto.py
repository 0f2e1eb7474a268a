"""Pure codec of the plant link: a daemon's driver and a simulated vehicle process
(`agentd emulate plant`, :mod:`sim.emulators.plant_vehicle`) over UDP. No sockets, no threads, no clock.

Protocol version 1. Every datagram is one msgpack map (string keys, at most
:data:`MAX_DATAGRAM_BYTES` bytes) with a header::

    v     int    protocol version, 1
    type  str    what it is (below)
    seq   int    the sender's sequence number, 0 <= seq < 2**63, increasing per session
    t     float  the sender's wall time of sending (s, time.time())

Driver -> vehicle, each also with ``sid`` (int, 0 <= sid < 2**63: the driver's session,
random per driver instance, so a restarted daemon's commands are not taken for old ones)::

    hello  the first datagram of a driver: "I fly you now" (answered by a state at once)
    ping   keep-alive (about 10 Hz): the vehicle keeps sending its state to this address
    vel    fly this velocity: vel [vx, vy, vz] world ENU m/s (|each| <= 50), yr yaw rate rad/s (|yr| <= 20)
    hold   stop and hover
    land   descend to the ground and stay landed

Vehicle -> driver (to the address that last sent a valid datagram)::

    state  p [x, y, z] world ENU m; vel [vx, vy, vz] world ENU m/s; yaw rad (counter-clockwise
           from east); landed bool; landing bool; ack int (seq of the newest command it
           applied, -1 none); vid int (the vehicle process's random boot id); plant str
           (kinematic, dynamic or rotorpy); cto float (its command timeout, s);
           timeouts int (commands that expired and braked it so far)

``t`` of a state is the vehicle's time of the sample. A datagram that is not such a map,
has another version or type, a missing key, a value of the wrong type or shape, or a
non-finite number, is rejected with a :class:`LinkError` whose ``reason`` is a short
counter name; unknown extra keys are ignored (a later minor addition stays readable).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import msgpack
import numpy as np

__all__ = ["COMMAND_TYPES", "MAX_DATAGRAM_BYTES", "MAX_SPEED_M_S", "MAX_YAW_RATE_RAD_S", "PROTOCOL_VERSION",
           "Command", "LinkError", "LinkState", "decode_command", "decode_state", "encode_command", "encode_state"]

PROTOCOL_VERSION = 1
MAX_DATAGRAM_BYTES = 512
MAX_SPEED_M_S = 50.0  #: largest velocity component a command may carry
MAX_YAW_RATE_RAD_S = 20.0
COMMAND_TYPES = ("hello", "ping", "vel", "hold", "land")
PLANT_KINDS = ("kinematic", "dynamic", "rotorpy")
_ID_LIMIT = 2**63


class LinkError(ValueError):
    """A datagram that is not a valid message; ``reason`` names the counter it is dropped under."""

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


@dataclass(frozen=True)
class Command:
    """One driver -> vehicle datagram."""

    kind: str  #: one of COMMAND_TYPES
    seq: int
    sid: int  #: the driver's session id
    t_s: float  #: the driver's wall time of sending
    velocity_world_m_s: np.ndarray | None = None  #: (3,) world ENU, for "vel"
    yaw_rate_rad_s: float = 0.0  #: for "vel"


@dataclass(frozen=True)
class LinkState:
    """One vehicle -> driver state datagram."""

    seq: int
    t_s: float  #: the vehicle's wall time of the sample
    position_m: np.ndarray  #: (3,) world ENU
    velocity_m_s: np.ndarray  #: (3,) world ENU
    yaw_rad: float
    landed: bool
    landing: bool
    ack: int  #: seq of the newest command applied, -1 none
    vid: int  #: the vehicle process's boot id
    plant: str
    command_timeout_s: float
    timeouts: int


# --------------------------------------------------------------------------- encoding


def encode_command(kind: str, seq: int, sid: int, t_s: float, velocity_world_m_s=None,
                   yaw_rate_rad_s: float = 0.0) -> bytes:
    if kind not in COMMAND_TYPES:
        raise ValueError(f"unknown command type {kind!r}")
    m = {"v": PROTOCOL_VERSION, "type": kind, "seq": int(seq), "sid": int(sid), "t": float(t_s)}
    if kind == "vel":
        m["vel"] = [float(c) for c in velocity_world_m_s]
        m["yr"] = float(yaw_rate_rad_s)
    return msgpack.packb(m, use_bin_type=True)


def encode_state(seq: int, t_s: float, position_m, velocity_m_s, yaw_rad: float, *, landed: bool, landing: bool,
                 ack: int, vid: int, plant: str, command_timeout_s: float, timeouts: int) -> bytes:
    m = {"v": PROTOCOL_VERSION, "type": "state", "seq": int(seq), "t": float(t_s),
         "p": _floats(position_m), "vel": _floats(velocity_m_s), "yaw": float(yaw_rad),
         "landed": bool(landed), "landing": bool(landing), "ack": int(ack), "vid": int(vid), "plant": str(plant),
         "cto": float(command_timeout_s), "timeouts": int(timeouts)}
    return msgpack.packb(m, use_bin_type=True)


def _floats(v) -> list[float]:
    """A sequence of numbers as Python floats (an array's tolist: the same values, fewer calls)."""
    return v.astype(float, copy=False).tolist() if isinstance(v, np.ndarray) else [float(c) for c in v]


# --------------------------------------------------------------------------- decoding


def _map(data) -> dict:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise LinkError("not_bytes")
    if len(data) > MAX_DATAGRAM_BYTES:
        raise LinkError("too_long", f"{len(data)} bytes > {MAX_DATAGRAM_BYTES}")
    try:
        m = msgpack.unpackb(bytes(data), raw=False, strict_map_key=True, max_str_len=64, max_bin_len=0,
                            max_array_len=8, max_map_len=32, max_ext_len=0)
    except Exception as e:  # msgpack raises several kinds (ExtraData, FormatError, StackError, ValueError)
        raise LinkError("not_msgpack", type(e).__name__) from None
    if not isinstance(m, dict):
        raise LinkError("not_a_map", type(m).__name__)
    v = m.get("v")
    if not _is_int(v) or v != PROTOCOL_VERSION:
        raise LinkError("version", f"v = {v!r}, this side speaks {PROTOCOL_VERSION}")
    return m


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _counter(m: dict, key: str, low: int = 0) -> int:
    v = m.get(key)
    if not _is_int(v) or not low <= v < _ID_LIMIT:
        raise LinkError(f"bad_{key}", f"{key} = {v!r}")
    return v


def _number(m: dict, key: str, limit: float = math.inf) -> float:
    v = m.get(key)
    if not (isinstance(v, (int, float)) and not isinstance(v, bool)):
        raise LinkError(f"bad_{key}", f"{key} = {v!r}")
    x = float(v)
    if not math.isfinite(x) or abs(x) > limit:
        raise LinkError(f"bad_{key}", f"{key} = {v!r}")
    return x


_NUMBER_TYPES = frozenset((int, float))  # what msgpack gives for a number (a bool is a type of its own)


def _vec3(m: dict, key: str, limit: float = math.inf) -> np.ndarray:
    v = m.get(key)
    if (type(v) is list and len(v) == 3 and _NUMBER_TYPES.issuperset(map(type, v)) and all(map(math.isfinite, v))
            and max(map(abs, v)) <= limit):
        return np.array(v, float)
    raise LinkError(f"bad_{key}", f"{key} = {v!r}")


def _bool(m: dict, key: str) -> bool:
    v = m.get(key)
    if not isinstance(v, bool):
        raise LinkError(f"bad_{key}", f"{key} = {v!r}")
    return v


def decode_command(data) -> Command:
    """A driver -> vehicle datagram; LinkError when it is not a valid one."""
    m = _map(data)
    kind = m.get("type")
    if kind not in COMMAND_TYPES:
        raise LinkError("unknown_type", f"type = {kind!r}")
    seq, sid, t_s = _counter(m, "seq"), _counter(m, "sid"), _number(m, "t")
    if kind == "vel":
        return Command(kind, seq, sid, t_s, _vec3(m, "vel", MAX_SPEED_M_S), _number(m, "yr", MAX_YAW_RATE_RAD_S))
    return Command(kind, seq, sid, t_s)


def decode_state(data) -> LinkState:
    """A vehicle -> driver datagram; LinkError when it is not a valid one."""
    m = _map(data)
    if m.get("type") != "state":
        raise LinkError("unknown_type", f"type = {m.get('type')!r}")
    plant = m.get("plant")
    if plant not in PLANT_KINDS:
        raise LinkError("bad_plant", f"plant = {plant!r}")
    ack = m.get("ack")
    if not _is_int(ack) or not -1 <= ack < _ID_LIMIT:
        raise LinkError("bad_ack", f"ack = {ack!r}")
    cto = _number(m, "cto")
    if cto < 0:
        raise LinkError("bad_cto", f"cto = {cto!r}")
    return LinkState(seq=_counter(m, "seq"), t_s=_number(m, "t"), position_m=_vec3(m, "p"), velocity_m_s=_vec3(m, "vel"),
                     yaw_rad=_number(m, "yaw"), landed=_bool(m, "landed"), landing=_bool(m, "landing"), ack=ack,
                     vid=_counter(m, "vid"), plant=plant, command_timeout_s=cto, timeouts=_counter(m, "timeouts"))
