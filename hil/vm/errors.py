"""Errors of the guest runner."""

from __future__ import annotations

from hil.errors import HilError


class VMError(HilError, RuntimeError):
    """The guest kit could not be built or the guest could not start or finish; says why."""


class VMTimeoutError(VMError, TimeoutError):
    """The guest command did not finish within its time budget (the guest was killed)."""
