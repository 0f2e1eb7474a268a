"""The log line every process of a fleet writes: time, process name, level, logger."""

from __future__ import annotations

import logging
import sys

__all__ = ["setup_logging"]


def setup_logging(level: str, name: str, file: str = "") -> None:
    """Root logging to stderr (and ``file`` when given) at ``level``, each line naming the
    process (``name``: the agent id, "router", "emulate px4 a1", ...)."""
    fmt = logging.Formatter(f"%(asctime)s.%(msecs)03d {name} %(levelname)s %(name)s: %(message)s", "%H:%M:%S")
    root = logging.getLogger()
    root.handlers.clear()
    root.setLevel(level.upper())
    h = logging.StreamHandler(sys.stderr)
    h.setFormatter(fmt)
    root.addHandler(h)
    if file:
        fh = logging.FileHandler(file)
        fh.setFormatter(fmt)
        root.addHandler(fh)
