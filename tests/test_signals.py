"""SIGTERM/SIGINT turned into an Event without a lock in the handler (agentd/runtime/signals.py).

A handler that sets the Event itself deadlocks when the signal lands while the main thread
is inside that Event's wait (seen in a daemon, stack in the failure table of docs/guides/fleet.md). Each
test runs a real child process and signals it from here."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

from fleetlib import ROOT

CHILD = """
import sys, threading, time
from agentd.runtime.signals import StopSignals
ev = threading.Event()
once = sys.argv[1] == "once"
calls = []
with StopSignals(ev, once=once, then=lambda: calls.append(1)):
    print("ready", flush=True)
    n, t0 = 0, time.monotonic()
    while time.monotonic() - t0 < float(sys.argv[2]):
        if ev.wait(0):  # the tightest loop on the Event's lock there is
            n += 0 if once else 1
            if not once:
                ev.clear()
print("events", n if not once else int(ev.is_set()), "then", len(calls), flush=True)
"""


def _storm(mode: str, run_s: float, storm_s: float, period_s: float) -> tuple[subprocess.CompletedProcess, int]:
    p = subprocess.Popen([sys.executable, "-c", CHILD, mode, str(run_s)], cwd=ROOT, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "ready"
        sent, t0 = 0, time.monotonic()
        while time.monotonic() - t0 < storm_s and p.poll() is None:
            os.kill(p.pid, signal.SIGTERM)
            sent += 1
            time.sleep(period_s)
        out, err = p.communicate(timeout=15)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(5)
    return subprocess.CompletedProcess(p.args, p.returncode, out, err), sent


def test_a_storm_of_signals_never_deadlocks_the_waiting_main_thread():
    r, sent = _storm("many", run_s=2.5, storm_s=2.0, period_s=0.0005)
    assert r.returncode == 0, (r.returncode, r.stderr[-2000:])
    events, calls = [int(x) for x in r.stdout.split()[1::2]]
    assert sent > 500 and events >= 1 and calls >= events, (sent, r.stdout)


def test_once_sets_the_event_runs_then_once_and_ignores_the_rest():
    r, sent = _storm("once", run_s=1.5, storm_s=0.5, period_s=0.005)
    assert r.returncode == 0, (r.returncode, r.stderr[-2000:])
    assert r.stdout.split() == ["events", "1", "then", "1"] and sent > 20, (sent, r.stdout)
