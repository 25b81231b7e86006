"""Test-wide checks: no python-can virtual bus may outlive the test that opened it."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from can.interfaces import virtual


@pytest.fixture(autouse=True)
def check_virtual_channels_closed() -> Iterator[None]:
    """Every virtual bus a test opens is shut down by its end (python-can's own leak check)."""
    yield
    leaked = {str(channel): len(queues) for channel, queues in virtual.channels.items()}
    virtual.channels.clear()
    assert not leaked, f"virtual CAN channels left open (channel: buses): {leaked}"
