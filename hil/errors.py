"""The one exception tree of hilgate.

Every error hilgate raises on purpose derives from :class:`HilError`; where an error also means
a built-in category, the subclass inherits that built-in too (as python-can's
``CanTimeoutError(CanError, TimeoutError)`` does), so callers may catch either.

>>> try:
...     raise ConfigError("scenario.yaml:3: rate_hz: must be > 0")
... except ValueError as exc:
...     print(type(exc).__name__, exc)
ConfigError scenario.yaml:3: rate_hz: must be > 0
"""

from __future__ import annotations


class HilError(Exception):
    """Root of every error hilgate raises on purpose."""


class ConfigError(HilError, ValueError):
    """A scenario, connection string or command-line value is invalid."""


class BusError(HilError, OSError):
    """The CAN bus could not be opened or used."""


class BusTimeoutError(BusError, TimeoutError):
    """A bus peer did not answer in time (relay start, lockstep barrier...)."""


class ProtocolError(HilError, ValueError):
    """A frame or packet could not be encoded or decoded."""


class ParameterError(HilError, ValueError):
    """A parameter name is unknown or its value is out of range."""


class RealizationError(HilError, ValueError):
    """A controller cannot be realized as requested (overflow, instability, bad coefficient)."""


class ProcessError(HilError, RuntimeError):
    """A managed process failed to start or died unexpectedly."""


class PeerTimeoutError(HilError, TimeoutError):
    """A MAVLink or CAN peer did not answer a request in time."""
