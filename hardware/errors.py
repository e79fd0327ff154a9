"""The one exception hierarchy of tdcr.

Every error the stack raises on purpose derives from :class:`TdcrError`, so a
CLI can catch it once and print one clear line.
"""

from __future__ import annotations


class TdcrError(Exception):
    """Base class of every error tdcr raises on purpose."""


class ConfigError(TdcrError):
    """A configuration file or value is invalid.

    The message names the file, the key, the value and what is allowed.
    """

    def __init__(self, source: str, key: str, value: object, allowed: str) -> None:
        self.source = source
        self.key = key
        self.value = value
        self.allowed = allowed
        super().__init__(f"{source}: key '{key}' = {value!r} is invalid; allowed: {allowed}")


class DataError(TdcrError):
    """An input data file is missing, malformed or lacks datasets."""


class SolverError(TdcrError):
    """A numerical solver failed in a way the caller must handle."""


class SimulationError(TdcrError):
    """The simulated plant diverged or was driven with invalid input."""


class LinkError(TdcrError):
    """The link to the robot (serial port or bridge) failed."""
