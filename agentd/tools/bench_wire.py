"""`agentd bench-wire`: what one message costs a daemon on its hot path, in this process.

Per call, median and p99 over ``rounds`` rounds of ``calls`` calls: decoding a neighbour's
state, which carries its plan (as the bus callback does, with the sender's id from the
key), encoding the daemon's own state and plan from its arrays (:func:`agentd.bus.wire.encode_fields`), and
decoding a vehicle link's state datagram (:func:`drivers.plant_link_proto.decode_state`).
The plan has ``Hu`` x 3 inputs and ``Hp`` x 3 predicted positions, the payloads are those
our encoder writes. No network: the bus's and the kernel's share is not in these figures.
"""

from __future__ import annotations

import time

import numpy as np

__all__ = ["run_bench_wire"]


def _per_call_us(fn, calls: int, rounds: int) -> dict[str, float]:
    fn()
    t = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        t.append((time.perf_counter() - t0) / calls * 1e6)
    return {"median_us": float(np.median(t)), "p99_us": float(np.percentile(t, 99)), "rounds": rounds, "calls": calls}


def run_bench_wire(Hu: int = 10, Hp: int = 15, calls: int = 2000, rounds: int = 20) -> dict:
    from agentd.bus import wire
    from drivers import plant_link_proto as link

    rng = np.random.default_rng(0)
    p, v, off = rng.normal(size=3), rng.normal(size=3), rng.normal(size=3)
    U, P = rng.normal(size=(Hu, 3)), rng.normal(size=(Hp, 3))
    state = dict(sender="a1", seq=5, tick=100, stamp_s=1712.5, position_m=p, velocity_m_s=v, offset_m=off, mode="flying",
                 controlled=True, path_seq=-1, reference_m=p, heading_rad=0.0, plan_u_m_s=U, predicted_m=P,
                 status="solved", solve_time_s=1e-4, iterations=3, work_s=1e-3, slack_max=0.0)
    s_bytes = wire.encode_fields("state", **state)
    d_bytes = link.encode_state(5, 1712.5, p, v, 0.1, landed=False, landing=False, ack=3, vid=7, plant="kinematic",
                                command_timeout_s=0.5, timeouts=0)
    cases = {
        "decode_state": lambda: wire.decode(s_bytes, "state", "a1"),
        "encode_state": lambda: wire.encode_fields("state", **state),
        "decode_vehicle_state": lambda: link.decode_state(d_bytes),
    }
    return {"Hu": Hu, "Hp": Hp, "bytes": {"state": len(s_bytes), "vehicle_state": len(d_bytes)},
            "per_call": {name: _per_call_us(fn, calls, rounds) for name, fn in cases.items()}}


# --------------------------------------------------------------------------- through the bus


def _loopback_session(port: int, listen: bool):
    """A peer session listening on, or connecting to, tcp/127.0.0.1:``port``."""
    from agentd.bus.transport import open_session
    from agentd.config.machine_settings import ZenohSettings

    ep = (f"tcp/127.0.0.1:{port}",)
    return open_session(ZenohSettings(listen=ep) if listen else ZenohSettings(connect=ep), what="bench-wire --bus")


def _publish_peers(port: int, peers: int, rate_hz: float, seconds: float, Hu: int, Hp: int) -> None:
    """The publisher's side (a process of its own): ``peers`` agents' states with their plans
    at ``rate_hz`` each, for ``seconds``, as the daemons encode them."""
    from agentd.bus import wire

    rng = np.random.default_rng(1)
    s = _loopback_session(port, listen=False)
    try:
        ids = [f"p{i:02d}" for i in range(1, peers + 1)]
        pubs = {a: s.declare_publisher(wire.state_key("bench", a)) for a in ids}
        t0, tick = time.time(), 0
        while time.time() < t0 + seconds:
            tick += 1
            for a, pub in pubs.items():
                p = rng.normal(size=3)
                pub.put(wire.encode_fields(
                    "state", sender=a, seq=tick, tick=tick, stamp_s=time.time(), position_m=p, velocity_m_s=p, offset_m=p,
                    mode="flying", controlled=True, path_seq=0, reference_m=p, heading_rad=0.0,
                    plan_u_m_s=rng.normal(size=(Hu, 3)), predicted_m=rng.normal(size=(Hp, 3)), status="solved",
                    solve_time_s=1e-4, iterations=3, work_s=1e-3, slack_max=0.0))
            left = t0 + tick / rate_hz - time.time()
            if left > 0:
                time.sleep(left)
    finally:
        s.close()


def run_bench_bus(peers: int = 29, rate_hz: float = 10.0, seconds: float = 8.0, Hu: int = 10, Hp: int = 15) -> dict:
    """What hearing its neighbours costs a daemon: ``peers`` neighbours publishing at
    ``rate_hz`` over Zenoh on 127.0.0.1 (a publisher process of its own) into one
    :class:`agentd.bus.fleet.FleetBus` of this process, as a daemon subscribes, its main
    thread taking a snapshot at ``rate_hz`` as a daemon's tick does. The CPU of this whole
    process (Zenoh's threads, the callbacks, the decode) over ``seconds``, minus nothing:
    per neighbour and tick, and as a share of one core; and the callbacks' own thread CPU
    per message."""
    import resource
    import subprocess
    import sys

    from agentd.bus.fleet import FleetBus
    from agentd.tools.launch import free_port

    port = free_port()
    s = _loopback_session(port, listen=True)
    ids = ["me"] + [f"p{i:02d}" for i in range(1, peers + 1)]
    bus = FleetBus(s, "bench", "me", ids)
    own = [0.0, 0]
    on_state = bus._on_state

    def timed(sample) -> None:
        t = time.thread_time()
        on_state(sample)
        own[0] += time.thread_time() - t
        own[1] += 1

    bus._on_state = timed
    settle_s = 1.5
    pub = None
    try:
        bus.open()
        pub = subprocess.Popen([sys.executable, "-c", "import sys; from agentd.tools.bench_wire import _publish_peers as p; "
                                f"p({port}, {peers}, {rate_hz!r}, {seconds + 2 * settle_s!r}, {Hu}, {Hp})"])
        time.sleep(settle_s)
        r0, n0, c0 = resource.getrusage(resource.RUSAGE_SELF), sum(v[0] for v in bus.links().values()), list(own)
        t_end = time.time() + seconds
        while time.time() < t_end:  # a daemon's tick takes what has arrived, at the neighbours' rate
            time.sleep(max(0.0, min(1.0 / rate_hz, t_end - time.time())))
            bus.snapshot()
        r1, n1, c1 = resource.getrusage(resource.RUSAGE_SELF), sum(v[0] for v in bus.links().values()), list(own)
    finally:
        if pub is not None and pub.poll() is None:  # measured: the rest of its course is not needed
            pub.terminate()
            try:
                pub.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                pub.kill()
                pub.wait()
        bus.close()
        s.close()
    cpu = (r1.ru_utime + r1.ru_stime) - (r0.ru_utime + r0.ru_stime)
    n = n1 - n0
    return {"peers": peers, "rate_hz": rate_hz, "seconds": seconds, "Hu": Hu, "Hp": Hp, "messages": n,
            "expected": int(peers * rate_hz * seconds), "drops": bus.drops.snapshot()["total"],
            "cpu_percent_of_a_core": 100.0 * cpu / seconds, "us_per_neighbour_tick": 1e6 * cpu / max(n, 1),
            "callback_us_per_message": 1e6 * (c1[0] - c0[0]) / max(c1[1] - c0[1], 1)}
