"""The host's own scheduling stalls, measured while a timing test runs.

A timing bound with a fixed spare breaks on a loaded machine (2 cores, other test
processes, a hypervisor). The tests that check a period or a deadline measure instead how
late the host woke a sleeping thread during the test (`agentd.tools.launch.HostProbe`, the
probe `agentd launch` runs beside a fleet), and allow that on top of their own bound.
A stall seen by the probe is the host's, not the code's under test.
"""

from __future__ import annotations

from agentd.tools.launch import HostProbe


class StallMeter:
    """``with StallMeter() as host: ...``; then ``host.max_s``: the longest a 5 ms sleep
    of a thread of this process overslept meanwhile (s), and ``host.total_s`` the sum."""

    def __init__(self) -> None:
        self._probe = HostProbe(threshold_s=0.0)  # keep every wake-up's lateness
        self.max_s = 0.0
        self.total_s = 0.0

    def __enter__(self) -> "StallMeter":
        self._probe.start()
        return self

    def __exit__(self, *exc) -> None:
        self._probe.stop()
        late = [s for _, s in self._probe.stalls]
        self.max_s = max(late, default=0.0)
        self.total_s = sum(late)

    def __repr__(self) -> str:
        return f"host stall max {self.max_s * 1e3:.1f} ms"
