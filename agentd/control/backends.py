"""The QP backends by name and the module each one needs: what the settings check a
``controller.solver.backend`` against, without importing the solvers themselves
(:mod:`agentd.control.qp` holds the wrappers)."""

from __future__ import annotations

import functools
import importlib.util

__all__ = ["BACKEND_MODULES", "installed_backends"]

#: every backend, in order of preference, with the Python module it needs
BACKEND_MODULES: dict[str, str] = {"osqp": "osqp", "daqp": "daqp", "proxsuite": "proxsuite", "piqp": "piqp"}


@functools.lru_cache(maxsize=1)
def _installed() -> tuple[str, ...]:
    return tuple(name for name, module in BACKEND_MODULES.items() if importlib.util.find_spec(module) is not None)


def installed_backends() -> list[str]:
    """The backends whose solver module can be imported here, in :data:`BACKEND_MODULES` order."""
    return list(_installed())
