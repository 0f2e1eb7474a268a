"""The daemon's view of its fleet on Zenoh: what it publishes, and the latest of what it hears.

Zenoh callbacks run on Zenoh's threads and stay small: a neighbour's state is put in an
inbox with its arrival time, as it came. Whoever reads the bus next (the tick's
:meth:`FleetBus.snapshot` or :meth:`FleetBus.wait_for`, the status) decodes and validates
what is in the inbox (:func:`agentd.bus.wire.decode`), keeps the newest messages per
neighbour and counts what is dropped, all in one loop under the lock. Zenoh's threads
then hold the interpreter's lock for a few microseconds per message instead of a whole
decode, out of the tick's way (docs/results/realtime.md measures both). A full inbox
(nobody reading) is decoded by the callback itself, so nothing waits unbounded. The
control tick never waits on the network: it takes a snapshot of what has arrived.

Membership comes from liveliness tokens (``dmpc/<fleet>/agent/<id>/alive``): a neighbour
whose token vanishes (its process died, or its link lease expired) is *lost* until the
token reappears.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import threading
import time
from collections import deque
from dataclasses import dataclass, field

from agentd.bus import wire
from agentd.bus.wire import CmdMsg, DropCounter, PlanMsg, StateMsg, WireError

__all__ = ["FleetBus", "Heard", "LinkStats"]

log = logging.getLogger("agentd.bus")

_KEEP_STATES = 4  #: states (and plans) kept per neighbour, to pair a plan with the state of its tick
_INBOX_PER_PEER = 8  #: states waiting undecoded per peer, at most, before the callback decodes them itself


@dataclass
class LinkStats:
    """Valid state messages received from one neighbour (for loss per link)."""

    received: int = 0
    first_seq: int = -1
    last_seq: int = -1


@dataclass
class Heard:
    """What this daemon holds of one neighbour. Messages are read-only; the lists are copies."""

    states: list[StateMsg] = field(default_factory=list)  #: newest last, at most a few
    plans: list[PlanMsg] = field(default_factory=list)  #: newest last, at most a few
    state_rx_s: float = 0.0  #: wall time the newest state arrived
    alive: bool = False  #: its liveliness token is present
    lost_at_s: float | None = None  #: when its token vanished (None: never lost, or back)

    @property
    def state(self) -> StateMsg | None:
        return self.states[-1] if self.states else None

    @property
    def plan(self) -> PlanMsg | None:
        return self.plans[-1] if self.plans else None

    def pair(self, before_tick: int | None = None) -> tuple[StateMsg | None, PlanMsg | None]:
        """The newest state (of a tick before ``before_tick``, when given) and the plan it
        carries (None for a bus that keeps no plans: the neighbour is then predicted to stay
        where it is)."""
        states = self.states if before_tick is None else [m for m in self.states if m.tick < before_tick]
        if not states:
            return None, None
        st = max(states, key=lambda m: m.tick)  # a late publication may arrive after a newer one
        for pl in reversed(self.plans):
            if pl.tick == st.tick:
                return st, pl
        return st, None


class FleetBus:
    """Publishers, subscribers and the liveliness token of one daemon.

    ``peers``: the other agent ids of the mission; messages from any other id are dropped
    (reason ``unknown_sender``), as are messages claiming this daemon's own id
    (``own_id``). Use as a context manager, or call :meth:`open` and :meth:`close`."""

    def __init__(self, session, fleet: str, me: str, peers, *, plans: bool = True, clock=time.time):
        self.session = session
        self.fleet = fleet
        self.me = me
        self.peers = frozenset(peers) - {me}
        self._drops = DropCounter()
        self._clock = clock
        self._want_plans = plans  # the decentralized architecture never uses them (states carry them)
        self._lock = threading.Lock()
        self._arrived = threading.Condition(self._lock)  # notified on a state's arrival while wait_for waits
        self._waiting = 0  # threads in wait_for (under the lock): arrivals notify only then
        self._heard: dict[str, _Slot] = {p: _Slot() for p in self.peers}
        self._links: dict[str, LinkStats] = {p: LinkStats() for p in self.peers}
        self._cmds: deque[CmdMsg] = deque(maxlen=64)
        self._cmd_seen: dict[str, int] = {}
        self._entities: list = []
        self._pubs: dict[str, object] = {}
        self._token = None
        self.published = {"state": 0, "status": 0, "config": 0}
        self._faults = None  # agentd.config.faults.LinkFaults, with the daemon's flight clock
        self._flight_time = None
        self._held: list = []  # delayed states: (release wall time, n, sender, msg, key)
        self._held_n = itertools.count()
        self._inbox: list[tuple[str, bytes, float]] = []  # states not decoded yet: (key, payload, arrival time)
        self._inbox_max = _INBOX_PER_PEER * max(1, len(self.peers))
        self._senders: dict[str, str] = {}  # key -> the peer it belongs to, for the keys seen valid

    @property
    def drops(self) -> DropCounter:
        """The messages dropped so far, by reason and key (what is in the inbox is judged first)."""
        with self._lock:
            self._drain()
        return self._drops

    def inject(self, faults, flight_time) -> None:
        """Apply the mission's network faults (:class:`agentd.config.faults.LinkFaults`) to the
        neighbours' state and plan messages from now on; ``flight_time()`` is the seconds
        since the fleet started (None before)."""
        self._faults, self._flight_time = faults, flight_time

    # ----------------------------------------------------------------- lifecycle
    def open(self) -> "FleetBus":
        import zenoh

        s, f = self.session, self.fleet
        cc = zenoh.CongestionControl.DROP  # the tick never blocks on a congested link
        for kind, key in (
            ("state", wire.state_key(f, self.me)),
            ("status", wire.status_key(f, self.me)),
            ("config", wire.config_key(f, self.me)),
        ):
            self._pubs[kind] = s.declare_publisher(key, congestion_control=cc)
        remote = zenoh.Locality.REMOTE
        self._entities.append(s.declare_subscriber(f"dmpc/{f}/agent/*/state", self._on_state, allowed_origin=remote))
        self._entities.append(s.declare_subscriber(f"dmpc/{f}/cmd/**", self._on_cmd))
        self._entities.append(s.liveliness().declare_subscriber(f"dmpc/{f}/agent/*/alive", self._on_alive, history=True))
        self._token = s.liveliness().declare_token(wire.alive_key(f, self.me))
        return self

    def close(self) -> None:
        for e in [self._token, *self._entities, *self._pubs.values()]:
            if e is None:
                continue
            try:
                e.undeclare()
            except Exception as err:  # the session may already be closed: nothing left to undeclare
                log.debug("undeclaring %r on close: %s", e, err)
        self._entities.clear()
        self._pubs.clear()
        self._token = None

    def __enter__(self) -> "FleetBus":
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    # ----------------------------------------------------------------- publish
    def publish(self, msg) -> None:
        """Put a validated message on its key (never blocks: congestion drops it)."""
        kind = msg.TYPE
        self._pubs[kind].put(wire.encode(msg))
        self.published[kind] += 1

    def publish_fields(self, kind: str, **values) -> None:
        """Put the state message (with its plan) of these field values on its key
        (:func:`agentd.bus.wire.encode_fields`: checked as the message checks them)."""
        self._pubs[kind].put(wire.encode_fields(kind, **values))
        self.published[kind] += 1

    def publish_command(self, msg: CmdMsg) -> None:
        """Put a fleet command on its key (a daemon that holds its fleet, with the reason). A
        command must not be lost to congestion: it waits for room (a queue full for long is a
        link that is down anyway). A router with the fleet's access control denies it: only
        operators may command the fleet (agentd/tools/acl.py)."""
        import zenoh

        self.session.put(wire.cmd_key(self.fleet, msg.command), wire.encode(msg),
                         congestion_control=zenoh.CongestionControl.BLOCK)

    # ----------------------------------------------------------------- read
    def snapshot(self) -> dict[str, Heard]:
        """A consistent copy of what is known of every peer (all peers of the mission)."""
        with self._lock:
            self._drain()
            if self._held:
                self._release(self._clock())
            return {
                p: Heard(list(sl.states), list(sl.plans), sl.state_rx_s, sl.alive, sl.lost_at_s) for p, sl in self._heard.items()
            }

    def wait_for(self, peers, tick: int, until_s: float) -> bool:
        """Wait until every peer in ``peers`` has a state of ``tick`` or later with the plan
        of that state's tick, or until ``until_s`` on this bus's clock. True if they all
        have. The daemon waits so for the data its plan must be drawn from (agentd/runtime/daemon.py,
        "One tick ahead"); the wait is bounded and short of the deadline."""
        peers = [p for p in peers if p in self._heard]
        with self._arrived:
            while True:
                self._drain()
                now = self._clock()
                if self._held:
                    self._release(now)
                if all(self._has(self._heard[p], tick) for p in peers):
                    return True
                left = until_s - now
                if left <= 0:
                    return False
                # held-back (fault-injected) messages are released by time, not by an arrival
                self._waiting += 1
                try:
                    self._arrived.wait(min(left, 0.002) if self._held else left)
                finally:
                    self._waiting -= 1

    @staticmethod
    def _has(sl: "_Slot", tick: int) -> bool:
        for st in reversed(sl.states):
            if st.tick >= tick:  # a state carries its plan
                return True
        return False

    def links(self) -> dict[str, tuple[int, int, int]]:
        with self._lock:
            self._drain()
            return {p: (ls.received, max(ls.first_seq, 0), max(ls.last_seq, 0)) for p, ls in self._links.items() if ls.received}

    def take_commands(self) -> list[CmdMsg]:
        out = []
        while self._cmds:
            try:
                out.append(self._cmds.popleft())
            except IndexError:
                break
        return out

    # ----------------------------------------------------------------- callbacks
    def _sender(self, key: str, kind: str) -> str | None:
        """The peer a key of ``kind`` belongs to, else None (counted; lock held)."""
        sender = self._senders.get(key)
        if sender is not None:
            return sender
        parsed = wire.parse_agent_key(key)
        if parsed is None or parsed[0] != self.fleet or parsed[2] != kind:
            self._drops.add(key[:120], "bad_key")
            return None
        sender = parsed[1]
        if sender == self.me:
            self._drops.add(key, "own_id")
            return None
        if sender not in self.peers:
            self._drops.add(key, "unknown_sender")
            return None
        self._senders[key] = sender  # one key per peer: bounded by the mission
        return sender

    def _drain(self) -> None:
        """Decode, judge and keep the states in the inbox, in their order of arrival (lock held)."""
        if not self._inbox:
            return
        box, self._inbox = self._inbox, []
        for key, payload, rx_s in box:
            try:
                sender = self._sender(key, "state")
                if sender is None:
                    continue
                try:
                    msg = wire.decode(payload, "state", sender)
                except WireError as e:
                    self._drops.add(key, e)
                    continue
                if self._faults is not None and self._injected(sender, msg, key, rx_s):
                    continue
                self._accept_state(sender, msg, key, rx_s)
            except Exception:  # never let one bad message stop the others
                log.exception("state message on %.120s", key)

    def _keep(self, history: deque, msg, key: str) -> bool:
        """Append ``msg`` to a neighbour's short history (under the lock). A lower seq at
        an older or equal tick is a duplicate or reordered message (dropped, "old_tick");
        a lower seq at a newer tick means the sender restarted (the history starts anew)."""
        if history and msg.seq <= history[-1].seq:
            if msg.tick <= history[-1].tick:
                self._drops.add(key, "old_tick")
                return False
            history.clear()
        history.append(msg)
        if len(history) > _KEEP_STATES:
            history.popleft()
        return True

    def _injected(self, sender: str, msg, key: str, now: float) -> bool:
        """Apply the injected network faults (lock held): True when the message was dropped
        or held back for later."""
        t = self._flight_time() if self._flight_time is not None else None
        if t is None:
            return False
        verdict, x = self._faults.admit(sender, t)
        if verdict == "drop":
            self._drops.add(key, x)
            return True
        if x > 0:
            heapq.heappush(self._held, (now + x, next(self._held_n), sender, msg, key))
            return True
        return False

    def _release(self, now: float) -> None:
        """Deliver the held-back messages that are due (lock held)."""
        while self._held and self._held[0][0] <= now:
            t, _, sender, msg, key = heapq.heappop(self._held)
            self._accept_state(sender, msg, key, t)

    def _accept_state(self, sender: str, msg, key: str, now: float) -> None:
        sl = self._heard[sender]
        if not self._keep(sl.states, msg, key):
            return
        if self._want_plans:  # the state's own plan, kept beside it (a restarted sender's history starts anew)
            if len(sl.states) == 1:
                sl.plans.clear()
            sl.plans.append(msg.plan)
            if len(sl.plans) > _KEEP_STATES:
                sl.plans.popleft()
        sl.state_rx_s = now
        ls = self._links[sender]
        if ls.received == 0 or msg.seq < ls.last_seq:  # the first, or a restarted sender's first
            ls.received = 0
            ls.first_seq = msg.seq
        ls.received += 1
        ls.last_seq = msg.seq

    def _on_state(self, sample) -> None:
        try:
            item = (str(sample.key_expr), sample.payload.to_bytes(), self._clock())
            with self._lock:
                self._inbox.append(item)
                if len(self._inbox) >= self._inbox_max:  # nobody is reading: judge them here
                    self._drain()
                if self._waiting:  # (a Condition's notify costs microseconds even with no one waiting)
                    self._arrived.notify_all()
        except Exception:  # never let a bad sample kill Zenoh's callback thread
            log.exception("state callback")

    def _on_cmd(self, sample) -> None:
        try:
            key = str(sample.key_expr)
            try:
                msg = wire.decode(sample.payload.to_bytes(), "cmd")
            except WireError as e:
                self._drops.add(key, e)
                return
            if key.rsplit("/", 1)[-1] != msg.command:
                self._drops.add(key, "bad_key")
                return
            last = self._cmd_seen.get(msg.sender)
            if last is not None and msg.seq == last:
                return  # a repeat of the command just taken
            self._cmd_seen[msg.sender] = msg.seq
            self._cmds.append(msg)
        except Exception:
            log.exception("cmd callback")

    def _on_alive(self, sample) -> None:
        try:
            import zenoh

            parsed = wire.parse_agent_key(str(sample.key_expr))
            if parsed is None or parsed[0] != self.fleet or parsed[2] != "alive" or parsed[1] not in self.peers:
                return
            pid = parsed[1]
            now = self._clock()
            with self._lock:
                sl = self._heard[pid]
                if sample.kind == zenoh.SampleKind.PUT:
                    sl.alive = True
                    sl.lost_at_s = None
                else:
                    sl.alive = False
                    sl.lost_at_s = now
            log.info("neighbour %s %s", pid, "is alive" if sample.kind == zenoh.SampleKind.PUT else "is LOST (token gone)")
        except Exception:
            log.exception("liveliness callback")


@dataclass
class _Slot:
    states: deque = field(default_factory=deque)
    plans: deque = field(default_factory=deque)
    state_rx_s: float = 0.0
    alive: bool = False
    lost_at_s: float | None = None
