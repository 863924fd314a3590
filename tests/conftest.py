"""Shared fixtures: free loopback ports and real Zenoh sessions (scouting off)."""

from __future__ import annotations

import socket
from collections.abc import Iterator

import pytest
import zenoh

from protocol.transport import ZenohSettings, loopback_settings, open_session


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def zenoh_port() -> int:
    return free_port()


@pytest.fixture
def zenoh_settings(zenoh_port: int) -> ZenohSettings:
    return loopback_settings(zenoh_port)


@pytest.fixture
def session_pair(zenoh_port: int) -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    """Two real sessions: one listens on the port, the other only connects to it."""
    ep = f"tcp/127.0.0.1:{zenoh_port}"
    listener = ZenohSettings(listen=(ep,), connect=())
    connector = ZenohSettings(listen=("tcp/127.0.0.1:0",), connect=(ep,))
    with open_session(listener) as a, open_session(connector) as b:
        yield a, b
