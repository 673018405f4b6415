"""Shared fixtures. Plain helpers live in ``tests/helpers.py`` (importable as ``tests.helpers``)."""

from __future__ import annotations

import os

import pytest

from sim import ports
from tests.helpers import free_tcp_port, free_udp_port, zenoh_peer_config


def _xdist_worker_env() -> None:
    """Under pytest-xdist, give each worker its own slice of 20000-32767 (below the kernel's
    ephemeral range) in ``FLIGHTD_PORT_RANGE``, inherited by every process its tests start, so
    two workers never pick the same port."""
    worker = os.environ.get("PYTEST_XDIST_WORKER", "")
    if not worker.startswith("gw"):
        return
    # xdist gives its workers an 80 x 24 terminal size in the environment; the processes our
    # tests start (under tmux, say) must see their own terminal, as they do without xdist
    os.environ.pop("COLUMNS", None)
    os.environ.pop("LINES", None)
    if os.environ.get(ports.ENV):
        return
    count = max(1, int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")))
    width = (32767 - 20000 + 1) // count
    lo = 20000 + int(worker[2:]) * width
    os.environ[ports.ENV] = f"{lo}-{lo + width - 1}"


_xdist_worker_env()


@pytest.fixture
def tcp_port() -> int:
    """A free TCP port on 127.0.0.1."""
    return free_tcp_port()


@pytest.fixture
def udp_port() -> int:
    """A free UDP port on 127.0.0.1."""
    return free_udp_port()


@pytest.fixture
def zenoh_buses():
    """Factory ``open_buses(n, **extra_json5) -> list[Bus]``: n peer sessions on loopback.

    Bus i listens on its own free port and connects to all earlier ones (a full mesh), multicast
    scouting off. Every bus opened through the factory is closed at teardown.
    """
    from flightd.io.bus import Bus

    opened: list[Bus] = []

    def open_buses(n: int = 2, **extra_json5: str) -> list[Bus]:
        ports: list[int] = []
        buses: list[Bus] = []
        for _ in range(n):
            port = free_tcp_port()
            bus = Bus.open(zenoh_peer_config(port, connect_ports=list(ports), **extra_json5))
            opened.append(bus)
            buses.append(bus)
            ports.append(port)
        return buses

    yield open_buses
    for bus in reversed(opened):
        bus.close()
