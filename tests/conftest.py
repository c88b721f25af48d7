"""Generic fixtures: a free loopback TCP port and a unique namespace per test."""

from __future__ import annotations

import socket
import uuid

import pytest


@pytest.fixture
def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def namespace() -> str:
    """A run id no other test uses, so that tests never cross-talk."""
    return f"test-{uuid.uuid4().hex[:12]}"
