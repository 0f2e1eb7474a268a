"""`agentd export FILE.mcap --foxglove OUT.mcap`: a recording as Foxglove reads it.

The recording's msgpack traffic is decoded and turned into the derived channels of
:mod:`agentd.tools.foxglove_scene` (a 3D scene, poses, transforms, plottable metrics and log
lines, protobuf and JSON with their schemas), and a layout for the mission's agents is
written beside it (OUT.layout.json, :mod:`agentd.tools.foxglove_layout`). OUT.mcap holds only those; the raw
channels stay in FILE.mcap (``--raw`` copies them too, so one file serves both
`agentd replay` and Foxglove, as `agentd record --foxglove` writes it).

:class:`Deriver` is the part the recorder and the live view share: raw bus messages
(key, payload, log time) in, derived messages out. It learns the mission from the first
valid config message (or is given one) and holds back what comes before it (at most
:data:`PENDING_MAX` messages, the oldest dropped and counted).
"""

from __future__ import annotations

import collections
import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import msgpack

from agentd.tools.foxglove_scene import Derived, FleetScene, Topic
from agentd.config.mission import Mission, MissionError, parse_mission
from agentd.runtime.recorder import LIBRARY, RecordingError, is_derived_topic, message_kind
from agentd.bus.wire import WireError, decode, parse_agent_key

__all__ = ["Deriver", "DerivedWriter", "export_foxglove", "foxglove_available", "layout_path"]

PENDING_MAX = 20_000  #: raw messages held while the mission is not known yet


def foxglove_available() -> str | None:
    """None if foxglove-sdk imports, else what to install."""
    try:
        import foxglove.messages  # noqa: F401
    except ImportError as e:
        return f"the Foxglove SDK is not installed ({e}): pip install 'foxglove-sdk>=0.30,<0.31'"
    return None


class Deriver:
    """Raw bus messages of one fleet -> derived Foxglove messages.

    ``take(key, payload, log_ns)`` returns the derived messages that message completes.
    Invalid payloads are counted per reason in ``failures`` and skipped, never raised."""

    def __init__(self, mission: Mission | None = None, *, source: str = "the bus"):
        self.scene: FleetScene | None = FleetScene(mission) if mission is not None else None
        self.source = source
        self.failures: collections.Counter[str] = collections.Counter()
        self.versions: collections.Counter[object] = collections.Counter()  #: the v of messages refused as bad_version
        self.pending_dropped = 0
        self.mission_from: str | None = "given" if mission is not None else None
        self._pending: collections.deque[tuple[str, bytes, int]] = collections.deque()
        self._keys: dict[str, tuple[str, str | None]] = {}


    def writer(self, mcap_writer) -> "DerivedWriter":
        """What writes the derived channels into ``mcap_writer`` (an open ``mcap.writer.Writer``)."""
        return DerivedWriter(mcap_writer)
    def take(self, key: str, payload: bytes, log_ns: int) -> list[Derived]:
        kind = self._key(key)[0]
        if self.scene is None:
            if kind == "config":
                self._learn(key, payload)
            if self.scene is None:
                if kind in ("state", "cmd", "alive"):
                    if len(self._pending) >= PENDING_MAX:
                        self._pending.popleft()
                        self.pending_dropped += 1
                    self._pending.append((key, payload, log_ns))
                return []
            out: list[Derived] = []
            while self._pending:
                out += self._derive(*self._pending.popleft())
            return out + self._derive(key, payload, log_ns)
        return self._derive(key, payload, log_ns)

    def flush(self) -> list[Derived]:
        return self.scene.flush() if self.scene is not None else []

    def _learn(self, key: str, payload: bytes) -> None:
        parsed = parse_agent_key(key)
        try:
            msg = decode(payload, "config", parsed[1] if parsed else None)
            self.scene = FleetScene(parse_mission(dict(msg.mission), f"{self.source} (config of {msg.sender})"))
            self.mission_from = f"config of {msg.sender}"
        except WireError as e:
            self._failed(e, payload)
        except (MissionError, ValueError, TypeError):
            self.failures["config: not a valid mission"] += 1

    def _failed(self, e: WireError, payload: bytes) -> None:
        self.failures[e.reason] += 1
        if e.reason == "bad_version":
            try:
                d = msgpack.unpackb(payload, raw=False, strict_map_key=False)
                self.versions[d.get("v") if isinstance(d, dict) else None] += 1
            except Exception:
                self.versions[None] += 1

    def _key(self, key: str) -> tuple[str, str | None]:
        """(kind, sender id or None) of a key, cached: a fleet has a few keys per agent."""
        got = self._keys.get(key)
        if got is None:
            parsed = parse_agent_key(key)
            got = (message_kind(key), parsed[1] if parsed else None)
            if len(self._keys) < 100_000:
                self._keys[key] = got
        return got

    def _derive(self, key: str, payload: bytes, log_ns: int) -> list[Derived]:
        kind, sender = self._key(key)
        try:
            if kind == "state":
                return self.scene.take_state(decode(payload, "state", sender), log_ns)
            if kind == "cmd":
                return self.scene.take_cmd(decode(payload, "cmd"), log_ns)
            if kind == "alive" and sender is not None:
                d = msgpack.unpackb(payload, raw=False)
                if isinstance(d, dict) and isinstance(d.get("alive"), bool):
                    return self.scene.take_alive(sender, d["alive"], log_ns)
        except WireError as e:
            self._failed(e, payload)
        except Exception:  # a synthetic alive payload that is not msgpack
            self.failures["not_msgpack"] += 1
        return []


class DerivedWriter:
    """Writes derived messages to an open ``mcap.writer.Writer``, registering each
    channel and schema the first time it is used."""

    def __init__(self, writer):
        self._w = writer
        self._schemas: dict[tuple[str, str], int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = collections.Counter()
        self.written = 0

    def channel(self, t: Topic) -> int:
        cid = self._channels.get(t.topic)
        if cid is None:
            sid = self._schemas.get((t.schema_name, t.topic if t.message_encoding == "json" else ""))
            if sid is None:
                sid = self._w.register_schema(t.schema_name, t.schema_encoding, t.schema_data)
                self._schemas[(t.schema_name, t.topic if t.message_encoding == "json" else "")] = sid
            cid = self._w.register_channel(t.topic, t.message_encoding, sid, {"source": "agentd derived"})
            self._channels[t.topic] = cid
        return cid

    def write(self, items) -> None:
        for d in items:
            cid = self.channel(d.topic)
            seq = self._seq[d.topic]
            self._seq[d.topic] = seq + 1
            self._w.add_message(cid, d.log_ns, d.data, d.log_ns, seq)
            self.written += 1


def _messages(path: str) -> Iterator[tuple[str, bytes, int, object]]:
    """(topic, payload, log ns, channel) in log-time order; RecordingError on a damaged file."""
    from mcap.reader import make_reader

    from agentd.tools.replay import open_finished

    with open_finished(path) as f:
        try:
            reader = make_reader(f)
            for schema, channel, msg in reader.iter_messages(log_time_order=True):
                yield channel.topic, msg.data, msg.log_time, (schema, channel, msg)
        except RecordingError:
            raise
        except Exception as e:
            raise RecordingError(f"{path}: the recording is damaged ({type(e).__name__}: {str(e)[:80]}): "
                                 f"run `agentd recover {path} OUT.mcap` first and export OUT.mcap") from None


def export_foxglove(src: str | Path, dst: str | Path, *, mission: Mission | None = None, raw: bool = False,
                    overwrite: bool = False, progress: Callable[[str], None] | None = None) -> dict:
    """Write ``dst`` from the recording ``src``; returns a summary (counts, frames, time).

    Raises :class:`RecordingError` for a missing, non-MCAP, truncated or damaged file, one
    from an unknown wire version, and one without a mission (no valid config message and
    no ``mission``)."""
    from mcap.writer import CompressionType, Writer

    src, dst = str(src), str(dst)
    need = foxglove_available()
    if need:
        raise RecordingError(need)
    if os.path.abspath(src) == os.path.abspath(dst):
        raise RecordingError(f"{dst}: the output would overwrite the recording it is made from")
    if os.path.exists(dst) and not overwrite:
        raise RecordingError(f"{dst}: exists already (pass --force to overwrite it)")
    t0 = time.perf_counter()
    deriver = Deriver(mission, source=src)
    if mission is None:  # the mission first, from the first valid config (a short pass over config channels only)
        for topic, data, _ns, _ in _messages(src):
            if message_kind(topic) == "config":
                deriver._learn(topic, data)
                if deriver.scene is not None:
                    break
    if deriver.scene is None:
        if deriver.versions:
            raise RecordingError(_version_text(src, deriver))
        raise RecordingError(f"{src}: no valid config message in the recording, so no mission: pass the mission file (--mission FILE)")
    tmp = dst + ".part"
    raw_in = 0
    with open(tmp, "wb") as out:
        w = Writer(out, compression=CompressionType.ZSTD)
        w.start(profile="", library=LIBRARY)
        dw = DerivedWriter(w)
        for t in deriver.scene.topics():  # every channel up front: a panel finds its topic even before its first message
            dw.channel(t)
        raw_schemas: dict[int, int] = {}
        raw_channels: dict[int, int] = {}
        next_note = t0 + 2.0
        for topic, data, ns, rec in _messages(src):
            raw_in += 1
            if raw and not is_derived_topic(topic):  # (a recording made with --foxglove: its derived channels are made anew)
                schema, channel, msg = rec
                if channel.id not in raw_channels:
                    if schema is not None and schema.id not in raw_schemas:
                        raw_schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
                    raw_channels[channel.id] = w.register_channel(channel.topic, channel.message_encoding,
                                                                  raw_schemas.get(schema.id, 0) if schema else 0, dict(channel.metadata))
                w.add_message(raw_channels[channel.id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
            dw.write(deriver._derive(topic, data, ns))
            if progress is not None and time.perf_counter() >= next_note:
                progress(f"agentd export: {raw_in} messages read, {deriver.scene.frames} frames")
                next_note += 2.0
        dw.write(deriver.flush())
        w.add_metadata("agentd-export", {"source": os.path.basename(src), "mission": deriver.scene.mission.name,
                                         "mission_from": deriver.mission_from or ""})
        w.finish()
    if deriver.scene.frames == 0:
        os.remove(tmp)
        if deriver.versions:
            raise RecordingError(_version_text(src, deriver))
        raise RecordingError(f"{src}: no valid state message in the recording: nothing to draw")
    os.replace(tmp, dst)
    from agentd.tools.foxglove_layout import fleet_layout

    layout = layout_path(dst)
    with open(layout, "w", encoding="utf-8") as f:
        f.write(fleet_layout([a.id for a in deriver.scene.mission.agents]) + "\n")
    return {"out": dst, "layout": layout, "source": src, "mission": deriver.scene.mission.name, "mission_from": deriver.mission_from,
            "messages_read": raw_in, "frames": deriver.scene.frames, "derived_messages": dw.written,
            "raw_copied": raw, "decode_failures": dict(deriver.failures), "wall_s": round(time.perf_counter() - t0, 3)}


def layout_path(dst: str) -> str:
    """OUT.mcap -> OUT.layout.json: where the export writes its Foxglove layout."""
    return (dst[: -len(".mcap")] if dst.endswith(".mcap") else dst) + ".layout.json"


def _version_text(src: str, d: Deriver) -> str:
    from agentd.tools.replay import version_text

    return version_text(src, d.versions)
