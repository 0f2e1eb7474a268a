"""Exceptions raised by the control core.

The control core never raises for a solver failure (that is a fallback, reported in the
result). It raises only for programming or configuration mistakes: settings that make no
sense, or a state that is not a finite number.
"""

from __future__ import annotations


class ControlError(Exception):
    """Base of every error the control core raises."""


class InvalidSettings(ControlError, ValueError):
    """A settings field has an impossible value.

    ``field`` is the dotted name of the field inside the settings tree (for example
    ``"horizon.Hu"``), so a configuration loader can name the key of its file.
    """

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


class InvalidState(ControlError, ValueError):
    """A state or neighbour message given to the controller is malformed or not finite."""
