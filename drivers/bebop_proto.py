"""Pure codec for Parrot's ARSDK3 protocol as a Bebop 2 speaks it over Wi-Fi: no sockets, no threads, no clock.

Layers of Parrot's ARSDK3 protocol over Wi-Fi, as the Bebop 2 speaks it:

- *Handshake* (TCP JSON to drone:44444): :func:`handshake_request`, :func:`parse_handshake_reply`,
  and :func:`handshake_reply` for an emulator.
- *Frames* (UDP, several per datagram): ``u8 type | u8 buffer | u8 seq | u32 size (LE, header
  included) | payload``. :func:`pack_frame`, :func:`unpack_datagram` (never raises),
  :func:`ack_for`, per-buffer :class:`SeqCounters` and duplicate detection :class:`Dedup`.
- *Commands* (frame payloads): ``u8 project | u8 class | u16 command (LE) | arguments``.
  :data:`COMMANDS`, :func:`encode_command`, :func:`decode_command`, and :func:`pcmd`.

Every id and argument list in :data:`COMMANDS` was checked against Parrot's arsdk-xml
(``xml/ardrone3.xml`` and ``xml/common.xml`` on its ``legacy-branch``, which carries the
Bebop 2 ids, and on ``master``). Decoded enums are plain ``int`` (for the flying state,
``FLYING_STATES[value]`` names it).
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass

__all__ = [
    "ACK", "DATA", "DATA_LOW_LATENCY", "DATA_WITH_ACK", "FRAME_TYPES",
    "BUF_PING", "BUF_PONG", "BUF_C2D_NONACK", "BUF_C2D_ACK", "BUF_C2D_EMERGENCY",
    "BUF_D2C_EVENT", "BUF_D2C_NAV",
    "HEADER_SIZE", "MAX_FRAME_SIZE", "COMMANDS", "FLYING_STATES", "HANDSHAKE_STATUS",
    "ProtoError", "Frame", "SeqCounters", "Dedup",
    "ack_buffer", "pack_frame", "unpack_datagram", "ack_for",
    "encode_command", "decode_command", "pcmd",
    "handshake_request", "parse_handshake_reply", "handshake_reply",
]


class ProtoError(ValueError):
    """Any problem decoding bytes from the peer; ``reason`` is a short text (also ``str(e)``)."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


# --- frames -------------------------------------------------------------------------------

ACK, DATA, DATA_LOW_LATENCY, DATA_WITH_ACK = 1, 2, 3, 4
FRAME_TYPES = frozenset((ACK, DATA, DATA_LOW_LATENCY, DATA_WITH_ACK))

BUF_PING = 0  #: drone -> controller, payload a timespec
BUF_PONG = 1  #: echo of the ping payload, unchanged
BUF_C2D_NONACK = 10  #: controller -> drone without ack (PCMD)
BUF_C2D_ACK = 11  #: controller -> drone with ack (commands; 150 ms ack timeout, 5 retries)
BUF_C2D_EMERGENCY = 12  #: controller -> drone with ack, retried forever
BUF_D2C_EVENT = 126  #: drone -> controller events, must be acked
BUF_D2C_NAV = 127  #: drone -> controller navdata, no ack

HEADER_SIZE = 7
#: Largest frame (header included) accepted or produced: the largest IPv4 UDP payload.
MAX_FRAME_SIZE = 65507

_HEADER = struct.Struct("<BBBI")


def ack_buffer(buffer_id: int) -> int:
    """The buffer id an ACK for ``buffer_id`` travels on: ``buffer_id + 128`` (``buffer_id`` in [0, 127])."""
    if not isinstance(buffer_id, int) or not 0 <= buffer_id <= 127:
        raise ValueError(f"buffer_id must be an int in [0, 127], got {buffer_id!r}")
    return buffer_id + 128


@dataclass(frozen=True)
class Frame:
    """One ARSDK3 network frame.

    ``type`` one of :data:`FRAME_TYPES`; ``buffer`` and ``seq`` in [0, 255]; ``payload`` bytes
    (a bytearray or memoryview is copied to bytes) of at most ``MAX_FRAME_SIZE - HEADER_SIZE``.
    """

    type: int
    buffer: int
    seq: int
    payload: bytes = b""

    def __post_init__(self) -> None:
        if self.type not in FRAME_TYPES or isinstance(self.type, bool):
            raise ValueError(f"frame type must be one of {sorted(FRAME_TYPES)}, got {self.type!r}")
        for name in ("buffer", "seq"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or not 0 <= v <= 255:
                raise ValueError(f"frame {name} must be an int in [0, 255], got {v!r}")
        if not isinstance(self.payload, (bytes, bytearray, memoryview)):
            raise ValueError(f"frame payload must be bytes, got {type(self.payload).__name__}")
        if not isinstance(self.payload, bytes):
            object.__setattr__(self, "payload", bytes(self.payload))
        if len(self.payload) > MAX_FRAME_SIZE - HEADER_SIZE:
            raise ValueError(f"frame payload of {len(self.payload)} bytes exceeds {MAX_FRAME_SIZE - HEADER_SIZE}")


def pack_frame(f: Frame) -> bytes:
    """The wire bytes of one frame: 7-byte header (size includes it) then the payload."""
    return _HEADER.pack(f.type, f.buffer, f.seq, HEADER_SIZE + len(f.payload)) + f.payload


def unpack_datagram(data: bytes) -> tuple[list[Frame], list[str]]:
    """Split one UDP datagram into its frames. Never raises.

    Returns ``(frames, errors)``. Frames are decoded in order; at the first bad frame (fewer
    than 7 bytes left, a size field smaller than the header, larger than what is left of the
    datagram or than :data:`MAX_FRAME_SIZE`, an unknown frame type) one error string is
    appended and **the rest of the datagram is dropped** (the frames before it are kept),
    since without a trustworthy size there is no next frame boundary. An empty datagram
    gives one error. A non-bytes argument gives one error too.
    """
    frames: list[Frame] = []
    errors: list[str] = []
    if not isinstance(data, (bytes, bytearray, memoryview)):  # bytes(7) would be 7 zero bytes, bytes([..]) a datagram
        return frames, [f"not bytes: {type(data).__name__}"]
    try:
        buf = bytes(data)
    except Exception as e:  # noqa: BLE001 - the contract is "never raises"
        return frames, [f"not bytes: {type(data).__name__} ({e})"]
    if not buf:
        return frames, ["empty datagram"]
    off = 0
    n = len(buf)
    while off < n:
        left = n - off
        if left < HEADER_SIZE:
            errors.append(f"truncated header at offset {off}: {left} bytes left, need {HEADER_SIZE}")
            break
        ftype, fbuf, fseq, size = _HEADER.unpack_from(buf, off)
        if size < HEADER_SIZE:
            errors.append(f"frame size {size} at offset {off} is smaller than the header")
            break
        if size > left:
            errors.append(f"frame size {size} at offset {off} exceeds the {left} bytes left")
            break
        if size > MAX_FRAME_SIZE:
            errors.append(f"frame size {size} at offset {off} exceeds {MAX_FRAME_SIZE}")
            break
        if ftype not in FRAME_TYPES:
            errors.append(f"unknown frame type {ftype} at offset {off}")
            break
        frames.append(Frame(ftype, fbuf, fseq, buf[off + HEADER_SIZE: off + size]))
        off += size
    return frames, errors


def ack_for(frame: Frame, counters: SeqCounters | None = None) -> Frame:
    """The ACK frame answering ``frame``: type ACK, buffer ``frame.buffer + 128``, payload ``[frame.seq]``.

    The ACK's own seq comes from ``counters.next(ack_buffer(frame.buffer))`` when a
    :class:`SeqCounters` is given (libARNetwork keeps a counter for each ack buffer; pass
    the sender's counters to mimic it), else it is 0. The drone only reads the payload.
    Acking a frame already on an ack buffer (``buffer >= 128``) raises ``ValueError``.
    """
    abuf = ack_buffer(frame.buffer)
    seq = counters.next(abuf) if counters is not None else 0
    return Frame(ACK, abuf, seq, bytes([frame.seq]))


class SeqCounters:
    """One sequence counter per buffer id, wrapping at 256; the first ``next`` of a buffer is 0."""

    def __init__(self) -> None:
        self._next: dict[int, int] = {}

    def next(self, buffer: int) -> int:
        """The seq for the next frame sent on ``buffer``: 0, 1, ..., 255, 0, ..."""
        if not isinstance(buffer, int) or not 0 <= buffer <= 255:
            raise ValueError(f"buffer must be an int in [0, 255], got {buffer!r}")
        seq = self._next.get(buffer, 0)
        self._next[buffer] = (seq + 1) & 0xFF
        return seq

    def reset(self) -> None:
        """Forget every counter (a new connection starts at 0 again)."""
        self._next.clear()


class Dedup:
    """Duplicate detection for received frames: remembers the last seq per buffer.

    ``is_new(buffer, seq)`` is True for the first frame of a buffer and whenever ``seq`` is
    not among the last ``window`` seqs accepted on that buffer, counted backwards modulo 256
    from the last one (so seq 0 after 255 is new). With the default ``window=1`` only an
    exact repeat of the last seq is a duplicate, which is what stop-and-wait retransmission
    (one outstanding frame per ack buffer) produces. A duplicate must still be acked, but
    not applied twice. A new frame becomes the last one.
    """

    def __init__(self, window: int = 1) -> None:
        if not isinstance(window, int) or not 1 <= window <= 128:
            raise ValueError(f"window must be an int in [1, 128], got {window!r}")
        self.window = window
        self._last: dict[int, int] = {}

    def is_new(self, buffer: int, seq: int) -> bool:
        last = self._last.get(buffer)
        if last is not None and (last - seq) % 256 < self.window:
            return False
        self._last[buffer] = seq & 0xFF
        return True

    def reset(self, buffer: int | None = None) -> None:
        """Forget one buffer's last seq, or every buffer's (after a reconnection)."""
        if buffer is None:
            self._last.clear()
        else:
            self._last.pop(buffer, None)


# --- commands -----------------------------------------------------------------------------

_F = (("current", "float"),)
_F3 = (("current", "float"), ("min", "float"), ("max", "float"))

#: name -> ((project, class, command), ((argument, type), ...)), arguments in XML order.
#: All verified against arsdk-xml (ardrone3.xml / common.xml, legacy-branch and master).
COMMANDS: dict[str, tuple[tuple[int, int, int], tuple[tuple[str, str], ...]]] = {
    "Piloting.FlatTrim": ((1, 0, 0), ()),
    "Piloting.TakeOff": ((1, 0, 1), ()),
    "Piloting.PCMD": ((1, 0, 2), (
        ("flag", "u8"), ("roll", "i8"), ("pitch", "i8"), ("yaw", "i8"), ("gaz", "i8"),
        ("timestampAndSeqNum", "u32"))),
    "Piloting.Landing": ((1, 0, 3), ()),
    "Piloting.Emergency": ((1, 0, 4), ()),
    "PilotingSettings.MaxTilt": ((1, 2, 1), _F),  # degrees
    "PilotingSettingsState.MaxTiltChanged": ((1, 6, 1), _F3),  # degrees
    "SpeedSettings.MaxVerticalSpeed": ((1, 11, 0), _F),  # m/s
    "SpeedSettings.MaxRotationSpeed": ((1, 11, 1), _F),  # deg/s
    "SpeedSettingsState.MaxVerticalSpeedChanged": ((1, 12, 0), _F3),  # m/s
    "SpeedSettingsState.MaxRotationSpeedChanged": ((1, 12, 1), _F3),  # deg/s
    "PilotingState.FlyingStateChanged": ((1, 4, 1), (("state", "enum"),)),  # FLYING_STATES
    "PilotingState.PositionChanged": ((1, 4, 4), (
        ("latitude", "double"), ("longitude", "double"), ("altitude", "double"))),  # 500 = unavailable
    "PilotingState.SpeedChanged": ((1, 4, 5), (
        ("speedX", "float"), ("speedY", "float"), ("speedZ", "float"))),  # m/s, NED per the XML
    "PilotingState.AttitudeChanged": ((1, 4, 6), (
        ("roll", "float"), ("pitch", "float"), ("yaw", "float"))),  # rad
    "PilotingState.AltitudeChanged": ((1, 4, 8), (("altitude", "double"),)),  # m above take-off
    "Common.AllStates": ((0, 4, 0), ()),
    "CommonState.AllStatesChanged": ((0, 5, 0), ()),  # the drone's "all states sent"
    "CommonState.BatteryStateChanged": ((0, 5, 1), (("percent", "u8"),)),
}

_BY_ID = {ids: name for name, (ids, _) in COMMANDS.items()}

FLYING_STATES = ("landed", "takingoff", "hovering", "flying", "landing", "emergency",
                 "usertakeoff", "motor_ramping", "emergency_landing")

# type -> (struct format, min, max) for the integer types; enums are i32 on the wire.
_INTS = {
    "u8": ("<B", 0, 0xFF), "i8": ("<b", -0x80, 0x7F),
    "u16": ("<H", 0, 0xFFFF), "i16": ("<h", -0x8000, 0x7FFF),
    "u32": ("<I", 0, 0xFFFFFFFF), "i32": ("<i", -0x80000000, 0x7FFFFFFF),
    "enum": ("<i", -0x80000000, 0x7FFFFFFF),
}
_FLOATS = {"float": "<f", "double": "<d"}
_CMD_HEADER = struct.Struct("<BBH")


def _encode_arg(cmd: str, arg: str, typ: str, value: object) -> bytes:
    where = f"{cmd} argument {arg!r} ({typ})"
    if typ in _INTS:
        fmt, lo, hi = _INTS[typ]
        if not isinstance(value, int) or isinstance(value, bool):
            raise ValueError(f"{where} must be an int, got {value!r}")
        if not lo <= value <= hi:
            raise ValueError(f"{where} = {value} is outside [{lo}, {hi}]")
        return struct.pack(fmt, value)
    if typ in _FLOATS:
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            raise ValueError(f"{where} must be a number, got {value!r}")
        try:
            return struct.pack(_FLOATS[typ], value)
        except OverflowError:
            raise ValueError(f"{where} = {value} does not fit in a {typ}") from None
    if typ == "string":
        if not isinstance(value, str):
            raise ValueError(f"{where} must be a str, got {value!r}")
        if "\0" in value:
            raise ValueError(f"{where} must not contain NUL")
        return value.encode("utf-8") + b"\0"
    raise ValueError(f"{where}: unknown argument type")  # a bad COMMANDS entry


def encode_command(name: str, *args: object) -> bytes:
    """The payload of command ``name`` (a key of :data:`COMMANDS`) with its arguments in order.

    Raises ``ValueError`` for an unknown name, a wrong number of arguments, or an argument
    of the wrong type or out of range for its wire type (the message names the argument).
    Floats are packed as IEEE float32/float64; a value too large for float32 is an error.
    """
    try:
        (project, cls, cmd), spec = COMMANDS[name]
    except KeyError:
        raise ValueError(f"unknown command name {name!r}") from None
    if len(args) != len(spec):
        raise ValueError(f"{name} takes {len(spec)} arguments {[a for a, _ in spec]}, got {len(args)}")
    parts = [_CMD_HEADER.pack(project, cls, cmd)]
    parts += [_encode_arg(name, arg, typ, v) for (arg, typ), v in zip(spec, args)]
    return b"".join(parts)


def decode_command(payload: bytes) -> tuple[str, dict[str, object]]:
    """``(name, {argument: value})`` of a command payload; enums decode to ``int``.

    Raises :class:`ProtoError` for a payload shorter than the 4-byte command header, ids
    not in :data:`COMMANDS` (``"unknown command 1,9,9"``), truncated arguments, a string
    without its NUL or not UTF-8, and trailing bytes after the last argument.
    """
    payload = bytes(payload)
    if len(payload) < _CMD_HEADER.size:
        raise ProtoError(f"truncated command header: {len(payload)} bytes")
    ids = _CMD_HEADER.unpack_from(payload, 0)
    name = _BY_ID.get(ids)
    if name is None:
        raise ProtoError("unknown command {},{},{}".format(*ids))
    off = _CMD_HEADER.size
    out: dict[str, object] = {}
    for arg, typ in COMMANDS[name][1]:
        if typ == "string":
            end = payload.find(b"\0", off)
            if end < 0:
                raise ProtoError(f"{name}: string {arg!r} has no NUL")
            try:
                out[arg] = payload[off:end].decode("utf-8")
            except UnicodeDecodeError:
                raise ProtoError(f"{name}: string {arg!r} is not UTF-8") from None
            off = end + 1
            continue
        fmt = _INTS[typ][0] if typ in _INTS else _FLOATS[typ]
        size = struct.calcsize(fmt)
        if off + size > len(payload):
            raise ProtoError(f"{name}: truncated argument {arg!r} ({typ})")
        out[arg] = struct.unpack_from(fmt, payload, off)[0]
        off += size
    if off != len(payload):
        raise ProtoError(f"{name}: {len(payload) - off} trailing bytes")
    return name, out


def _pct(name: str, value: float) -> int:
    if not isinstance(value, (int, float)) or isinstance(value, bool) or math.isnan(value):
        raise ValueError(f"PCMD {name} must be a number, got {value!r}")
    return int(round(min(100.0, max(-100.0, float(value)))))


def pcmd(roll_pct: int, pitch_pct: int, yaw_pct: int, gaz_pct: int, seq: int,
         timestamp_ms: int = 0) -> bytes:
    """The ``Piloting.PCMD`` payload (send it on :data:`BUF_C2D_NONACK`, type DATA).

    Each percentage (roll of MaxTilt, + right; pitch of MaxTilt, + nose down = forward; yaw
    of max rotation speed, + clockwise; gaz of max vertical speed, + up) is clamped to
    [-100, 100] and rounded to an int. ``flag`` is 1 when roll or pitch is non-zero after
    that. ``timestampAndSeqNum`` follows arsdk-xml: the command seq ``seq`` in [0, 255] in
    the high 8 bits, ``timestamp_ms`` (keep 0 if unused; only its low 24 bits are sent) in
    the low 24 bits. This module has no clock: the caller passes both.
    """
    roll, pitch, yaw, gaz = (_pct(n, v) for n, v in (
        ("roll_pct", roll_pct), ("pitch_pct", pitch_pct), ("yaw_pct", yaw_pct), ("gaz_pct", gaz_pct)))
    if not isinstance(seq, int) or isinstance(seq, bool) or not 0 <= seq <= 255:
        raise ValueError(f"PCMD seq must be an int in [0, 255], got {seq!r}")
    if not isinstance(timestamp_ms, int) or isinstance(timestamp_ms, bool) or timestamp_ms < 0:
        raise ValueError(f"PCMD timestamp_ms must be a non-negative int, got {timestamp_ms!r}")
    flag = 1 if (roll or pitch) else 0
    return encode_command("Piloting.PCMD", flag, roll, pitch, yaw, gaz,
                          (seq << 24) | (timestamp_ms & 0xFFFFFF))


# --- handshake ----------------------------------------------------------------------------

HANDSHAKE_STATUS = {0: "ok", -4000: "error", -3999: "busy", -3998: "not ready", -3997: "wrong product"}


def _check_port(what: str, port: object) -> int:
    if not isinstance(port, int) or isinstance(port, bool) or not 1 <= port <= 65535:
        raise ValueError(f"{what} must be an int in [1, 65535], got {port!r}")
    return port


def handshake_request(d2c_port: int, controller_name: str = "agentd",
                      controller_type: str = "agentd") -> bytes:
    """The JSON object the controller sends over TCP to drone:44444 (UTF-8, no trailing NUL).

    ``d2c_port`` is the UDP port this controller listens on for the drone (default 43210 on
    Parrot's side).
    """
    _check_port("d2c_port", d2c_port)
    return json.dumps({"controller_type": controller_type, "controller_name": controller_name,
                       "d2c_port": d2c_port}).encode("utf-8")


def parse_handshake_reply(data: bytes) -> dict:
    """The drone's JSON reply as a dict, once checked: ``status`` 0 and ``c2d_port`` in [1, 65535].

    Tolerates trailing NULs and whitespace. Raises :class:`ProtoError` for bytes that are not
    UTF-8 JSON, JSON that is not an object, a missing or non-int ``status``, a non-zero
    status (the text names it: -4000 error, -3999 busy, -3998 not ready, -3997 wrong
    product), a missing, non-int or out-of-range ``c2d_port``.
    """
    try:
        text = bytes(data).rstrip(b"\0 \t\r\n").decode("utf-8")
        reply = json.loads(text)
    except (UnicodeDecodeError, ValueError, TypeError) as e:
        raise ProtoError(f"handshake reply is not JSON: {e}") from None
    except RecursionError:  # json.loads of "[[[[..." recurses once per level
        raise ProtoError("handshake reply is not JSON: nested too deeply") from None
    if not isinstance(reply, dict):
        raise ProtoError(f"handshake reply is not a JSON object but {type(reply).__name__}")
    status = reply.get("status")
    if status is None:
        raise ProtoError("handshake reply has no status")
    if not isinstance(status, int) or isinstance(status, bool):
        raise ProtoError(f"handshake status is not an int: {status!r}")
    if status != 0:
        raise ProtoError(f"handshake refused: status {status} ({HANDSHAKE_STATUS.get(status, 'unknown')})")
    port = reply.get("c2d_port")
    if port is None:
        raise ProtoError("handshake reply has no c2d_port")
    if not isinstance(port, int) or isinstance(port, bool) or not 1 <= port <= 65535:
        raise ProtoError(f"handshake c2d_port out of range: {port!r}")
    return reply


def handshake_reply(c2d_port: int, status: int = 0, *, nul: bool = True, **extra: object) -> bytes:
    """The drone's JSON reply (for an emulator): ``status``, ``c2d_port`` and any ``extra`` keys.

    Ends with one NUL byte, as the Bebop firmware's reply does (third-party clients such as
    pyparrot drop the reply's last byte before parsing it); ``nul=False`` leaves it out, as
    some firmware versions do. :func:`parse_handshake_reply` accepts either.
    """
    _check_port("c2d_port", c2d_port)
    return json.dumps({"status": status, "c2d_port": c2d_port, **extra}).encode("utf-8") + (b"\0" if nul else b"")
