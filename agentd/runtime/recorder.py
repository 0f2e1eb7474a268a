"""Record a fleet's bus traffic to MCAP (`agentd record`) and repair a killed recording
(`agentd recover`).

Layout of a recording (one file per run):

- one MCAP channel per Zenoh key, topic = the key (``dmpc/<fleet>/agent/<id>/state``),
  message encoding ``msgpack``, the payload exactly as it was on the bus (garbage too);
- one schema per message type (state (with its plan), status, config, cmd, mocap, truth, alive and
  unknown), schema encoding ``jsonschema``: a JSON Schema text of the msgpack map;
- log_time = the recorder's wall clock when the sample arrived (ns since the Unix
  epoch), publish_time = the payload's ``"t"`` in ns when it is a finite number (else the
  log time), sequence = its ``"seq"`` when an int in [0, 2**32) (else 0);
- liveliness changes as the synthetic topic ``dmpc/<fleet>/agent/<id>/alive``, payload
  ``{"type": "alive", "v": SCHEMA_VERSION, "from": id, "alive": bool, "t": wall time s}``;
- metadata ``agentd`` (fleet, start time, tool) at the start and ``agentd.end``
  (stop time, messages, dropped) when the file is finished.

:class:`McapRecorder` never blocks its caller: a writer thread drains a bounded queue
and flushes the file at least every ``flush_period_s``, so a SIGKILL loses at most about
a second; :func:`recover` rewrites such a file into a valid one.
"""

from __future__ import annotations

import collections
import json
import logging
import math
import os
import threading
import time
from collections.abc import Mapping
from typing import Any

import msgpack

from agentd.bus.wire import COMMANDS, MODES, PLAN_STATUSES, SCHEMA_VERSION, is_valid_name, parse_agent_key

__all__ = [
    "KINDS",
    "MAX_QUEUED",
    "McapRecorder",
    "RecordingError",
    "alive_payload",
    "check_mcap_magic",
    "message_kind",
    "recover",
    "schema_text",
]

log = logging.getLogger("agentd.recorder")
MCAP_MAGIC = b"\x89MCAP0\r\n"
MAX_QUEUED = 200_000  #: messages waiting for the writer thread; more are counted as dropped
KINDS = ("state", "status", "config", "cmd", "mocap", "truth", "alive", "unknown")
MESSAGE_ENCODING = "msgpack"
SCHEMA_ENCODING = "jsonschema"
LIBRARY = "agentd-record"
_POLL_S = 0.02  #: the writer thread looks at its queue this often when idle
_MAX_SEQUENCE = 2**32 - 1  #: MCAP's sequence is a uint32
_MAX_TIME_NS = 2**64 - 1


class RecordingError(ValueError):
    """A recording file is missing, not MCAP, truncated or lacks what is asked of it.
    The message names the file and says what to do."""


# --------------------------------------------------------------------------- keys and schemas


def is_derived_topic(topic: str) -> bool:
    """A channel derived for Foxglove (``record --foxglove``: ``/scene``, ``/tf``, ...), not
    bus traffic: their topics start with '/', which no Zenoh key does."""
    return topic.startswith("/")


def message_kind(key: str) -> str:
    """The message type a key carries: one of :data:`KINDS` ("unknown" when no type fits)."""
    parsed = parse_agent_key(key)
    if parsed is not None:
        return parsed[2]
    parts = key.split("/")
    if len(parts) == 4 and parts[0] == "dmpc" and parts[2] == "cmd" and is_valid_name(parts[1]) and is_valid_name(parts[3]):
        return "cmd"
    return "unknown"


def _num(desc: str) -> dict:
    return {"type": "number", "description": desc}


def _int(desc: str) -> dict:
    return {"type": "integer", "minimum": 0, "description": desc}


def _vec3(desc: str) -> dict:
    return {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3, "description": desc}


def _rows3(desc: str) -> dict:
    return {"type": "array", "items": _vec3("one row (x, y, z)"), "minItems": 1, "description": desc}


def _header(kind: str) -> dict:
    return {
        "type": {"const": kind},
        "v": {"const": SCHEMA_VERSION, "description": "schema version"},
        "from": {"type": "string", "description": "sender id (the agent id in the key)"},
        "seq": _int("sender's sequence number"),
        "t": _num("sender wall time (s since the Unix epoch)"),
    }


_FIELDS: dict[str, dict[str, dict]] = {
    "state": {
        "tick": _int("global tick index round(tick start / T)"),
        "p": _vec3("position, world ENU (m)"),
        "vel": _vec3("velocity, world ENU (m/s)"),
        "off": _vec3("current formation offset d_i (m)"),
        "mode": {"enum": list(MODES)},
        "ctl": {"type": "boolean", "description": "false for an anchor"},
        "pseq": {"type": "integer", "minimum": -1,
                 "description": "the formation path in force: -1 none, 0 the mission's, else the number of the goto/path command"},
        "ref": _vec3("the path's reference point at this tick, world ENU (m); the position without a path"),
        "hdg": _num("the path's heading at this tick (rad, counter-clockwise from east)"),
        "u": _rows3("planned inputs (Hu, 3), m/s; row 0 was sent this tick"),
        "pred": _rows3("predicted positions (Hp, 3), m"),
        "st": {"enum": list(PLAN_STATUSES)},
        "solve": _num("solver time (s)"),
        "it": _int("solver iterations"),
        "work": _num("the daemon's work on this tick up to publishing it (s); 0 for a kept plan"),
        "slack": _num("largest slack used on a safety row (m-like units of the row; 0: every hard row held)"),
    },
    "status": {
        "mode": {"enum": list(MODES)},
        "drv": {"type": "string", "description": "driver name"},
        "drv_ok": {"type": "boolean"},
        "ticks": _int("ticks run"),
        "miss": _int("deadline misses"),
        "fb": _int("fallback ticks"),
        "lag99": _num("p99 of tick start minus grid time (s)"),
        "age50": _num("median neighbour state age at use (s)"),
        "age99": _num("p99 neighbour state age at use (s)"),
        "links": {"type": "object", "additionalProperties": {"type": "array", "items": {"type": "integer"}, "minItems": 3, "maxItems": 3},
                  "description": "neighbour id -> [received, first_seq, last_seq] of its state messages"},
        "drops": {"type": "object", "additionalProperties": {"type": "integer"}, "description": "rejected messages by reason"},
        "alive": {"type": "array", "items": {"type": "string"}, "description": "neighbours whose liveliness token is present"},
    },
    "config": {
        "drv": {"type": "string", "description": "driver name"},
        "mission": {"type": "object", "description": "agentd.config.mission.mission_to_dict of the daemon's mission"},
    },
    "truth": {
        "p": _vec3("true position of the simulated vehicle, world ENU (m)"),
        "vel": _vec3("true velocity, world ENU (m/s)"),
        "yaw": _num("true heading, counter-clockwise from east (rad)"),
    },
    "cmd": {
        "cmd": {"enum": list(COMMANDS)},
        "offs": {"type": "object", "additionalProperties": _vec3("new offset (m)"), "description": "agent id -> offset, for \"formation\""},
        "pts": {"type": "array", "items": _vec3("one waypoint (x, y, z), world ENU (m)"),
                "description": "the waypoints of \"goto\" (one) and \"path\"; empty for the other commands"},
        "speed": _num("goto/path: speed along the waypoints (m/s); 0: times gives the timing"),
        "times": {"type": "array", "items": {"type": "number"}, "description": "goto/path: arrival time at each waypoint after the command's tick (s)"},
        "hdgs": {"type": "array", "items": {"type": "number"}, "description": "goto/path: formation heading at each waypoint (deg); empty: kept"},
        "why": {"type": "string", "description": "hold/land: why (a daemon holding its fleet says why); empty otherwise"},
    },
}


def schema_text(kind: str) -> bytes:
    """The JSON Schema (UTF-8 text) of one message type's msgpack map."""
    if kind == "unknown":
        doc = {"description": "a key that matches no agentd message type: the payload is recorded as it was (it may not be msgpack)"}
    elif kind == "mocap":
        doc = {"type": "object", "properties": _header("mocap"), "additionalProperties": True,
               "description": "external pose source; agentd.bus.wire defines no mocap message yet, so only the common header is described"}
    elif kind == "alive":
        props = {k: v for k, v in _header("alive").items() if k != "seq"}
        props["alive"] = {"type": "boolean", "description": "true: the liveliness token appeared; false: it vanished"}
        props["t"] = _num("recorder wall time of the change (s since the Unix epoch)")
        doc = {"type": "object", "properties": props, "required": sorted(props), "additionalProperties": False,
               "description": "synthetic: written by the recorder from the liveliness token dmpc/<fleet>/agent/<id>/alive"}
    else:
        props = {**_header(kind), **_FIELDS[kind]}
        doc = {"type": "object", "properties": props, "required": sorted(props), "additionalProperties": False,
               "description": f"agentd.bus.wire {kind} message (msgpack map)"}
    doc = {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": f"agentd.{kind}", **doc}
    return json.dumps(doc, indent=1, sort_keys=True).encode()


def alive_payload(agent_id: str, alive: bool, t_s: float) -> bytes:
    """The msgpack payload of the synthetic alive topic."""
    return msgpack.packb({"type": "alive", "v": SCHEMA_VERSION, "from": agent_id, "alive": bool(alive), "t": float(t_s)}, use_bin_type=True)


def _header_times(payload: bytes, log_time_ns: int) -> tuple[int, int]:
    """(publish_time_ns, sequence) from a payload's "t" and "seq", tolerantly: anything
    that does not decode gives (log_time_ns, 0)."""
    try:
        d = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception:  # garbage is recorded as it is
        return log_time_ns, 0
    if not isinstance(d, dict):
        return log_time_ns, 0
    publish_ns = log_time_ns
    t = d.get("t")
    if isinstance(t, (int, float)) and not isinstance(t, bool) and math.isfinite(t) and 0 <= t < _MAX_TIME_NS / 1e9:
        publish_ns = min(int(round(t * 1e9)), _MAX_TIME_NS)
    seq = d.get("seq")
    seq_ok = isinstance(seq, int) and not isinstance(seq, bool) and 0 <= seq <= _MAX_SEQUENCE
    return publish_ns, seq if seq_ok else 0


# --------------------------------------------------------------------------- the recorder


def _compression(name: str):
    from mcap.writer import CompressionType

    table = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
    if name not in table:
        raise ValueError(f"compression must be one of {', '.join(table)}, not {name!r}")
    return table[name]


class McapRecorder:
    """Writes (key, payload, log time) triples to an MCAP file from any thread.

    ``add`` appends to a queue and returns at once; a writer thread registers channels
    and schemas lazily and writes the messages, finishing the chunk and flushing the file
    at least every ``flush_period_s``. Over :data:`MAX_QUEUED` waiting messages, ``add``
    drops and counts (``dropped``). Use as a context manager, or call :meth:`close`.
    ``metadata``: written as the MCAP metadata record "agentd" (strings only; keep
    machine paths and host names out of it).
    """

    def __init__(self, path: str, *, chunk_size: int = 64 * 1024, flush_period_s: float = 0.5,
                 compression: str = "zstd", metadata: Mapping[str, str] | None = None,
                 max_queued: int = MAX_QUEUED, derive=None):
        from mcap.writer import Writer

        if not (isinstance(flush_period_s, (int, float)) and math.isfinite(flush_period_s) and flush_period_s > 0):
            raise ValueError(f"flush_period_s must be a finite number > 0, not {flush_period_s!r}")
        kind = _compression(compression)
        self.path = str(path)
        self._flush_period_s = float(flush_period_s)
        self._max_queued = int(max_queued)
        self._queue: collections.deque[tuple[str, bytes, int]] = collections.deque()
        self._lock = threading.Lock()  # guards the counters, never held during I/O
        self._dropped = 0
        self._counts: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._error: BaseException | None = None
        self._closing = threading.Event()
        self._closed = False
        #: derives more channels on the writer thread, beside the raw ones (agentd.tools.export.Deriver:
        #: Foxglove's): ``derive.writer(mcap_writer)`` makes what writes them, ``derive.take`` feeds it
        self._derive = derive
        self._derive_errors = 0
        self._derived = None
        self._file = open(self.path, "wb")
        try:
            self._writer = Writer(self._file, chunk_size=int(chunk_size), compression=kind)
            self._writer.start(profile="", library=LIBRARY)
            if metadata:
                self._writer.add_metadata("agentd", {str(k): str(v) for k, v in metadata.items()})
            self._writer.flush()
            if derive is not None:
                self._derived = derive.writer(self._writer)
        except BaseException:
            self._file.close()
            raise
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._thread.start()

    # -- producer side

    def add(self, key: str, payload: bytes, log_time_ns: int) -> None:
        """Queue one message (thread-safe, never blocks on I/O)."""
        with self._lock:
            if self._closing.is_set() or self._error is not None or len(self._queue) >= self._max_queued:
                self._dropped += 1
                return
            self._queue.append((key, payload, log_time_ns))

    @property
    def dropped(self) -> int:
        """Messages not written: the queue was full, or the writer had failed or closed."""
        with self._lock:
            return self._dropped

    @property
    def error(self) -> BaseException | None:
        """The exception that stopped the writer thread (a full disk), or None."""
        return self._error

    def counts(self) -> dict[str, int]:
        """{key: messages written so far} (a copy)."""
        with self._lock:
            return dict(self._counts)

    def derived_summary(self) -> dict[str, Any] | None:
        """What the Foxglove derivation wrote (None without one)."""
        if self._derived is None:
            return None
        d = self._derive
        return {"messages": self._derived.written, "frames": d.scene.frames if d.scene is not None else 0,
                "mission_from": d.mission_from, "errors": self._derive_errors, "decode_failures": dict(d.failures),
                "held_before_mission_dropped": d.pending_dropped}

    def queued(self) -> int:
        return len(self._queue)

    # -- writer thread

    def _channel(self, key: str) -> int:
        cid = self._channels.get(key)
        if cid is None:
            kind = message_kind(key)
            sid = self._schemas.get(kind)
            if sid is None:
                sid = self._writer.register_schema(f"agentd.{kind}", SCHEMA_ENCODING, schema_text(kind))
                self._schemas[kind] = sid
            cid = self._writer.register_channel(key, MESSAGE_ENCODING, sid, {"kind": kind})
            self._channels[key] = cid
        return cid

    def _write(self, key: str, payload: bytes, log_time_ns: int) -> None:
        publish_ns, seq = _header_times(payload, log_time_ns)
        self._writer.add_message(self._channel(key), log_time_ns, payload, publish_ns, seq)
        with self._lock:
            self._counts[key] = self._counts.get(key, 0) + 1
        if self._derived is not None:
            try:
                self._derived.write(self._derive.take(key, payload, log_time_ns))
            except Exception:  # a bug in the scene must never cost the raw recording
                self._derive_errors += 1
                if self._derive_errors == 1:
                    log.exception("deriving the Foxglove channels (the raw channels are still recorded)")

    def _drain(self, limit: int = 5000) -> int:
        n = 0
        while n < limit:
            try:
                item = self._queue.popleft()
            except IndexError:
                break
            self._write(*item)
            n += 1
        return n

    def _run(self) -> None:
        last_flush_s = time.monotonic()
        dirty = False
        try:
            while True:
                closing = self._closing.is_set()
                n = self._drain()
                dirty = dirty or n > 0
                now_s = time.monotonic()
                if dirty and now_s - last_flush_s >= self._flush_period_s:
                    self._writer.flush()
                    last_flush_s, dirty = now_s, False
                if closing and not self._queue:
                    return
                if n == 0:
                    self._closing.wait(min(_POLL_S, self._flush_period_s / 4))
        except BaseException as e:  # a full disk, a closed file: stop writing, keep the error
            with self._lock:
                self._error = e
                self._dropped += len(self._queue)
                self._queue.clear()

    # -- lifecycle

    def close(self, end_metadata: Mapping[str, str] | None = None) -> None:
        """Drain the queue, write the summary (``finish``) and close the file. Idempotent.
        Raises the writer thread's error, if it had one."""
        if self._closed:
            return
        self._closed = True
        self._closing.set()
        self._thread.join(timeout=120.0)
        try:
            if self._thread.is_alive():
                raise RecordingError(f"{self.path}: the MCAP writer did not finish within 120 s")
            if self._error is None:
                end = {"stop_time_ns": str(time.time_ns()), "messages": str(sum(self.counts().values())),
                       "dropped": str(self.dropped)}
                end.update({str(k): str(v) for k, v in (end_metadata or {}).items()})
                if self._derived is not None:
                    try:
                        self._derived.write(self._derive.flush())
                    except Exception:
                        self._derive_errors += 1
                    end["foxglove_messages"] = str(self._derived.written)
                    end["foxglove_errors"] = str(self._derive_errors)
                self._writer.add_metadata("agentd.end", end)
                self._writer.finish()
        finally:
            self._file.close()
        if self._error is not None:
            raise self._error

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# --------------------------------------------------------------------------- subscribing


def subscribe_fleet(session, fleet: str, rec, keys: tuple[str, ...] = ("**",)) -> list:
    """Declare the bus subscribers of ``dmpc/<fleet>/<key>`` for each of ``keys`` (every
    key of the fleet by default) and the liveliness subscriber; returns them. ``rec`` is a
    :class:`McapRecorder`, or anything with its ``add(key, payload, log_time_ns)`` (the
    live view): each sample and each token change (as the synthetic alive payload) is
    handed to it with its arrival time."""
    import zenoh

    def on_sample(sample) -> None:
        rec.add(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())

    def on_token(sample) -> None:
        now_ns = time.time_ns()
        key = str(sample.key_expr)
        parsed = parse_agent_key(key)
        agent_id = parsed[1] if parsed is not None else key
        rec.add(key, alive_payload(agent_id, sample.kind == zenoh.SampleKind.PUT, now_ns / 1e9), now_ns)

    return [
        *(session.declare_subscriber(f"dmpc/{fleet}/{k}", on_sample) for k in keys),
        session.liveliness().declare_subscriber(f"dmpc/{fleet}/agent/*/alive", on_token, history=True),
    ]


# --------------------------------------------------------------------------- recover


def check_mcap_magic(path: str) -> int:
    """Raise :class:`RecordingError` unless ``path`` is a readable file starting with the
    MCAP magic; returns its size in bytes."""
    try:
        with open(path, "rb") as f:
            head = f.read(len(MCAP_MAGIC))
        size = os.path.getsize(path)
    except FileNotFoundError:
        raise RecordingError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise RecordingError(f"{path}: is a directory, not an MCAP file") from None
    except OSError as e:
        raise RecordingError(f"{path}: cannot read: {e.strerror or e}") from None
    if head != MCAP_MAGIC:
        raise RecordingError(f"{path}: not an MCAP file (no MCAP magic at its start)")
    return size


class _Rewriter:
    """Copies records read from a broken MCAP into a new writer, remapping ids."""

    def __init__(self, writer):
        self.writer = writer
        self.schemas: dict[int, int] = {}
        self.channels: dict[int, int] = {}
        self.messages = 0
        self.orphans = 0  #: messages whose channel record was lost
        self.metadata = 0

    def take(self, record) -> None:
        from mcap.records import Attachment, Channel, Message, Metadata, Schema

        w = self.writer
        if isinstance(record, Schema) and record.id not in self.schemas:
            self.schemas[record.id] = w.register_schema(record.name, record.encoding, record.data)
        elif isinstance(record, Channel) and record.id not in self.channels:
            sid = self.schemas.get(record.schema_id, 0)
            self.channels[record.id] = w.register_channel(record.topic, record.message_encoding, sid, dict(record.metadata))
        elif isinstance(record, Message):
            cid = self.channels.get(record.channel_id)
            if cid is None:
                self.orphans += 1
                return
            w.add_message(cid, record.log_time, record.data, record.publish_time, record.sequence)
            self.messages += 1
        elif isinstance(record, Metadata):
            w.add_metadata(record.name, dict(record.metadata))
            self.metadata += 1
        elif isinstance(record, Attachment):
            w.add_attachment(record.create_time, record.log_time, record.name, record.media_type, record.data)


def recover(src: str, dst: str) -> dict:
    """Rewrite the readable part of a (possibly truncated) MCAP ``src`` into a valid
    ``dst``: schemas, channels, messages, metadata and attachments up to the first record
    that cannot be read. Returns ``{"out", "messages", "channels", "schemas", "metadata",
    "orphan_messages", "truncated", "lost_bytes", "tail_error"}``; ``lost_bytes`` is the
    size of the unreadable tail (a killed writer's open chunk, its partly written record).
    Raises :class:`RecordingError` when ``src`` is missing or not MCAP at all."""
    from mcap.records import Footer
    from mcap.stream_reader import StreamReader
    from mcap.writer import Writer

    size = check_mcap_magic(src)
    if os.path.abspath(src) == os.path.abspath(dst):
        raise RecordingError(f"{dst}: the output must be another file than the input")
    tmp = f"{dst}.{os.getpid()}.tmp"
    truncated, tail_error, good_offset = True, "", len(MCAP_MAGIC)
    try:
        with open(src, "rb") as f, open(tmp, "wb") as out:
            writer = Writer(out)
            writer.start(profile="", library=LIBRARY + " (recovered)")
            copy = _Rewriter(writer)
            reader = StreamReader(f, validate_crcs=True, record_size_limit=max(size, 1))
            try:
                for record in reader.records:
                    copy.take(record)
                    good_offset = f.tell()
                    if isinstance(record, Footer):
                        truncated = False
            except Exception as e:  # the broken tail: whatever the reader raises there
                tail_error = f"{type(e).__name__}: {e}"[:200]
            writer.finish()
        os.replace(tmp, dst)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return {"out": str(dst), "messages": copy.messages, "channels": len(copy.channels), "schemas": len(copy.schemas),
            "metadata": copy.metadata, "orphan_messages": copy.orphans, "truncated": truncated,
            "lost_bytes": max(size - good_offset, 0) if truncated else 0, "tail_error": tail_error or None}
