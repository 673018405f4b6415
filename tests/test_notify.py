"""sd_notify against a real AF_UNIX datagram socket standing in for systemd."""

from __future__ import annotations

import logging
import os
import socket
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

from flightd.io.notify import Notifier

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture
def fake_systemd(tmp_path):
    """A bound AF_UNIX datagram socket on a filesystem path; yields (path, socket)."""
    path = str(tmp_path / "notify.sock")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(path)
    s.settimeout(5.0)
    yield path, s
    s.close()


def _recv(s: socket.socket) -> str:
    return s.recv(4096).decode()


def test_messages_arrive_on_path_socket(fake_systemd):
    path, s = fake_systemd
    n = Notifier.from_env({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000"})
    assert n.enabled and n.watchdog_period_s == 1.0
    assert n.ready()
    assert _recv(s) == "READY=1"
    assert n.status("hovering\nat 2 m")
    assert _recv(s) == "STATUS=hovering at 2 m"
    assert n.watchdog()
    assert _recv(s) == "WATCHDOG=1"
    assert n.ready("connected")
    assert _recv(s) == "READY=1\nSTATUS=connected"
    assert n.extend_timeout(30)
    assert _recv(s) == "EXTEND_TIMEOUT_USEC=30000000"
    assert n.stopping("landing")
    assert _recv(s) == "STOPPING=1\nSTATUS=landing"
    assert n.sent == 6 and n.send_errors == 0
    n.close()


def test_abstract_namespace_socket():
    name = f"flightd-test-{uuid.uuid4().hex}"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(b"\0" + name.encode())
    s.settimeout(5.0)
    try:
        n = Notifier.from_env({"NOTIFY_SOCKET": "@" + name})
        assert n.ready()
        assert _recv(s) == "READY=1"
        assert n.watchdog_period_s is None
        assert n.watchdog() is False  # no WATCHDOG_USEC: nothing sent
        n.status("x")
        assert _recv(s) == "STATUS=x"  # the next datagram is the status, not a watchdog
    finally:
        s.close()


def test_no_socket_is_a_noop():
    n = Notifier.from_env({})
    assert not n.enabled
    assert n.ready() is False and n.status("x") is False and n.watchdog() is False
    assert n.stopping() is False and n.sent == 0 and n.send_errors == 0


def test_watchdog_pid(fake_systemd):
    path, _s = fake_systemd
    env = {"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "500000"}
    mine = Notifier.from_env({**env, "WATCHDOG_PID": str(os.getpid())})
    assert mine.watchdog_period_s == 0.25
    other = Notifier.from_env({**env, "WATCHDOG_PID": "1"})
    assert other.watchdog_period_s is None and other.watchdog() is False
    for bad in (
        {"WATCHDOG_USEC": "soon"},
        {"WATCHDOG_USEC": "100", "WATCHDOG_PID": "me"},
        {"WATCHDOG_USEC": "0"},
    ):
        assert Notifier.from_env({"NOTIFY_SOCKET": path, **bad}).watchdog_period_s is None


def test_send_failure_never_raises_and_logs_once(tmp_path, caplog):
    n = Notifier.from_env({"NOTIFY_SOCKET": str(tmp_path / "missing.sock")})
    with caplog.at_level(logging.WARNING, logger="flightd.io.notify"):
        for _ in range(3):
            assert n.ready() is False
    assert n.send_errors == 3
    assert sum("sd_notify" in r.getMessage() for r in caplog.records) == 1


def test_bad_socket_value_disables(caplog):
    with caplog.at_level(logging.WARNING, logger="flightd.io.notify"):
        n = Notifier.from_env({"NOTIFY_SOCKET": "vsock:2:1234"})
    assert not n.enabled and n.ready() is False
    assert any("NOTIFY_SOCKET" in r.getMessage() for r in caplog.records)


def test_from_a_child_process_via_environment(fake_systemd):
    """The real use: a separate process reads $NOTIFY_SOCKET from its environment."""
    path, s = fake_systemd
    code = "from flightd.io.notify import Notifier; n = Notifier.from_env(); n.ready('up'); n.watchdog()"
    env = {**os.environ, "NOTIFY_SOCKET": path, "WATCHDOG_USEC": "1000000", "PYTHONPATH": str(REPO)}
    env.pop("WATCHDOG_PID", None)
    subprocess.run([sys.executable, "-c", code], env=env, check=True, timeout=60)
    assert _recv(s) == "READY=1\nSTATUS=up"
    assert _recv(s) == "WATCHDOG=1"


def test_a_systemd_that_stops_reading_never_blocks_the_sender(tmp_path):
    """WATCHDOG=1 comes from the control thread: a full socket queue must fail fast, not block."""
    import threading

    path = str(tmp_path / "stuck.sock")
    stuck = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    stuck.bind(path)  # bound, never read
    try:
        n = Notifier.from_env({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "1000000"})
        results: list[bool] = []
        t = threading.Thread(target=lambda: results.extend(n.watchdog() for _ in range(2000)), daemon=True)
        t.start()
        t.join(10.0)
        assert not t.is_alive(), "notify blocked on a socket nobody reads"
        assert results.count(True) >= 1 and results.count(False) >= 1
        assert n.send_errors == results.count(False)
    finally:
        stuck.close()
