"""``sim.ports``: the ports a simulated mission hands its processes, inside ``FLIGHTD_PORT_RANGE``."""

from __future__ import annotations

import socket

import pytest

from sim import ports


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("abc", "not LO-HI"),
        ("30000", "LO-HI"),
        ("30010-30000", "LO <= HI"),
        ("80-90", "1024"),
        ("1-x", "not LO-HI"),
    ],
)
def test_a_malformed_range_is_named(text, fragment):
    with pytest.raises(ports.PortRangeError) as e:
        ports.port_range(text)
    assert fragment in str(e.value) and ports.ENV in str(e.value)


def test_unset_means_the_kernel_picks(monkeypatch):
    monkeypatch.delenv(ports.ENV, raising=False)
    assert ports.port_range() is None
    p = ports.free_port(socket.SOCK_DGRAM)
    assert 0 < p <= 65535


def _free_window(n: int) -> int:
    """The first port of ``n`` consecutive TCP ports of this worker's own range (conftest; no
    other worker uses it), searched from its top, that this process has not handed out yet and
    that are free now: earlier tests of the same worker may hold, or have been handed, some."""
    lo_w, hi_w = ports.port_range() or (20000, 32767)
    for lo in range(hi_w - n + 1, lo_w - 1, -1):
        window = range(lo, lo + n)
        if all(
            (socket.SOCK_STREAM, p) not in ports._handed and ports._bindable(socket.SOCK_STREAM, p)
            for p in window
        ):
            return lo
    pytest.fail(f"no {n} free TCP ports in a row in {lo_w}-{hi_w}")


def test_ports_come_from_the_range_never_twice_then_run_out(monkeypatch):
    lo = _free_window(6)
    hi = lo + 5
    monkeypatch.setenv(ports.ENV, f"{lo}-{hi}")
    # one port of the range held by someone else is skipped
    held = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    held.bind(("127.0.0.1", lo + 2))
    try:
        got = [ports.free_port(socket.SOCK_STREAM) for _ in range(5)]
        assert len(set(got)) == 5 and all(lo <= p <= hi for p in got), got
        assert lo + 2 not in got
        with pytest.raises(ports.PortRangeError, match="no free TCP port left"):
            ports.free_port(socket.SOCK_STREAM)
    finally:
        held.close()
