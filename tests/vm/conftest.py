"""Guest-only tests: skipped with a reason unless ``vcan0`` exists (i.e. inside the hil.vm guest).

Run them in the guest with ``python -m hil.vm test`` (or ``hil vm test``).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from vcan_helpers import HERE, VCAN_SYS, Peer


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Mark every test under tests/vm ``vm`` and skip it where there is no vcan0."""
    have = VCAN_SYS.exists()
    skip = pytest.mark.skip(
        reason=f"{VCAN_SYS} absent: guest-only test, run it with `python -m hil.vm test`"
    )
    for item in items:
        if HERE in Path(str(item.path)).resolve().parents:
            item.add_marker(pytest.mark.vm)
            if not have:
                item.add_marker(skip)


@pytest.fixture
def peers() -> Iterator[list[Peer]]:
    """Started peers are appended here and killed after the test if still running."""
    started: list[Peer] = []
    yield started
    for p in started:
        p.kill()
