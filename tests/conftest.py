"""Shared fixtures: a python-can-remote relay per test module, free ports."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from hil.bus.relay import RelayProcess


@pytest.fixture(scope="module")
def relay() -> Iterator[RelayProcess]:
    """A relay on 127.0.0.1 at a free port, stopped after the module."""
    r = RelayProcess().start()
    try:
        yield r
    finally:
        r.close()
