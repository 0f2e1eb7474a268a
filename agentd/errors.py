"""What the command-line modules share: the user-error type and the JSON they print.

Kept apart from :mod:`agentd.cli` so that ``python -m agentd.cli`` (where the running
module is ``__main__``) and the modules it imports agree on one class object.
"""

from __future__ import annotations

import json
import math

__all__ = ["UsageError", "dump_json"]


class UsageError(Exception):
    """A mistake on the command line; printed as one line, exit status 2."""


def _json_default(o):
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _clean(o):
    """Replace non-finite floats by None so the output is strict JSON."""
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, dict):
        return {k: _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    return o


def dump_json(obj) -> str:
    """``obj`` as indented strict JSON (numpy scalars and arrays as numbers and lists, NaN and inf as null)."""
    return json.dumps(_clean(obj), indent=2, default=_json_default)
