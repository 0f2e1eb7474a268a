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
