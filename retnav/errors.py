"""Typed exceptions shared by every stage.

Every message names the field or file, quotes the bad value and says what would be valid,
so that a user can fix the input without reading the code.
"""

from __future__ import annotations

from typing import Any


class RetnavError(Exception):
    """Base class of every error raised on purpose by retnav."""


class ConfigError(RetnavError, ValueError):
    """A configuration value is invalid.

    Args:
        field: dotted name of the field, e.g. ``"eye.semi_axes_mm"``.
        value: the offending value, quoted in the message.
        valid: what would be accepted, e.g. ``"a positive number of mm"``.
    """

    def __init__(self, field: str, value: Any, valid: str) -> None:
        self.field, self.value, self.valid = field, value, valid
        super().__init__(f"{field}={value!r} is invalid: expected {valid}")


class GeometryError(RetnavError, ValueError):
    """Bad input to, or a degenerate result of, a geometric estimation."""


class ControlError(RetnavError, RuntimeError):
    """A controller could not produce a valid command."""


class DataError(RetnavError, IOError):
    """A recording, cache or artifact on disk is missing, corrupt or mismatched."""


class SimulationError(RetnavError, RuntimeError):
    """The simulated world was asked for something physically impossible."""
