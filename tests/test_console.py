"""The fleet console (:mod:`flightd.console`): ``flightd ctl status [--watch]`` as a real process
against vehicles publishing real ``wire.encode_state`` payloads on loopback Zenoh, the plain table
when stdout is not a terminal, the rich table redrawn in place under tmux, and the
acknowledgement lines ``flightd ctl COMMAND`` prints."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import threading
import time

import pytest

from flightd import console
from flightd.io import wire
from tests.helpers import free_tcp_port, wait_until, zenoh_endpoint, zenoh_peer_config

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


class FakeVehicle:
    """A real Zenoh session publishing one vehicle's state at 20 Hz, as a daemon does; it obeys
    ``hold`` from ``ready``/``track`` like the daemon and reports other commands as ignored."""

    def __init__(self, vid: int, mission_state: str):
        from flightd.io.bus import Bus

        self.vid = vid
        self.port = free_tcp_port()
        self.mission_state = mission_state
        self.last_error = ""
        self._seen: set[tuple[str, int]] = set()
        self.bus = Bus.open(zenoh_peer_config(self.port))
        self.pub = self.bus.publisher(wire.state_key(vid))
        self._subs = [
            self.bus.session.declare_subscriber(wire.command_key(k), self._on_cmd)
            for k in (vid, wire.ALL_VEHICLES)
        ]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _on_cmd(self, sample) -> None:
        cmd = wire.decode_command(bytes(sample.payload.to_bytes()))
        if (cmd.sender, cmd.seq) in self._seen:
            return  # ctl repeats each command; the daemon drops the repeats
        self._seen.add((cmd.sender, cmd.seq))
        if cmd.command == "hold" and self.mission_state == "track":
            self.mission_state = "hold"
        else:
            self.last_error = f"{cmd.command} ignored in state {self.mission_state}"

    def state(self) -> wire.VehicleState:
        return wire.VehicleState(
            vehicle_id=self.vid,
            stamp_s=time.time(),
            mission_state=self.mission_state,
            position_m=[float(self.vid), 0.5, 1.5],
            velocity_m_s=[0.0, 0.0, 0.0],
            q=[1.0, 0.0, 0.0, 0.0],
            reference_m=[float(self.vid), 0.5, 1.25],
            flight_mode="OFFBOARD",
            armed=True,
            last_error=self.last_error,
            drops={"mocap": self.vid},
            peers_active=[3 - self.vid],
        )

    def _run(self) -> None:
        while not self._stop.wait(0.05):
            self.pub.put(wire.encode_state(self.state()))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        for s in self._subs:
            s.undeclare()
        self.bus.close()


@pytest.fixture
def fleet():
    vs = [FakeVehicle(1, "track"), FakeVehicle(2, "ready")]
    yield vs
    for v in vs:
        v.close()


def connect_args(vs) -> list[str]:
    return [a for v in vs for a in ("--connect", zenoh_endpoint(v.port))]


def flightd(*args, timeout=60):
    return subprocess.run(
        [sys.executable, "-m", "flightd.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=REPO,
    )


def test_plain_table_rows_and_alignment():
    st = wire.VehicleState(
        vehicle_id=7,
        stamp_s=0.0,
        mission_state="track",
        position_m=[1.0, -2.0, 1.5],
        velocity_m_s=[0.0, 0.0, 0.0],
        q=[1.0, 0.0, 0.0, 0.0],
        reference_m=[1.0, -2.0, 1.0],
        flight_mode="OFFBOARD",
        last_error="start ignored in state track",
        drops={"a": 2, "b": 3},
        peers_active=[3, 2],
        peers_avoided=[4],
    )
    r = console.row(console.Heard(st, recv_s=10.0), now_s=12.25)
    assert r == ("7", "track", "OFFBOARD", "no", "1.00,-2.00,1.50", "0.50", "no", "2,3", "4", "5", "2.2",
                 "start ignored in state track")  # fmt: skip
    text = console.plain_table([r, console.row(console.Heard(st, 12.0), 12.0)])
    header, *lines = text.splitlines()
    assert header.split() == list(console.COLUMNS)
    # the columns line up, and everything but the last error splits on whitespace
    assert {line.index("OFFBOARD") for line in lines} == {header.index("MODE")}
    assert lines[0].split()[: len(console.COLUMNS) - 1] == list(r[:-1])


def test_status_lists_every_vehicle_with_its_state(fleet):
    r = flightd("ctl", "status", *connect_args(fleet), "--timeout", "3")
    assert r.returncode == 0, r.stderr
    header, *lines = r.stdout.splitlines()
    assert header.split()[:3] == ["ID", "STATE", "MODE"]
    by_id = {line.split()[0]: line.split() for line in lines}
    assert set(by_id) == {"1", "2"}, r.stdout
    assert by_id["1"][1:5] == ["track", "OFFBOARD", "yes", "1.00,0.50,1.50"]
    assert by_id["2"][1] == "ready" and by_id["2"][5] == "0.25" and by_id["2"][7] == "1"


def test_status_with_nobody_there_says_so():
    r = flightd("ctl", "status", "--connect", zenoh_endpoint(free_tcp_port()), "--timeout", "0.5")
    assert r.returncode == 1 and "no vehicle heard on flightd/*/state" in r.stderr


def test_commands_print_which_vehicles_acted(fleet):
    r = flightd("ctl", "hold", "--all", *connect_args(fleet), "--timeout", "10")
    assert r.returncode == 0, r.stderr
    assert "vehicle 1: acted: track -> hold" in r.stdout, r.stdout
    assert "vehicle 2: refused: hold ignored in state ready" in r.stdout, r.stdout
    r = flightd("ctl", "land", "--vehicle", "1", *connect_args(fleet[:1]), "--timeout", "10")
    assert r.returncode == 0, r.stderr
    assert "vehicle 1: refused: land ignored in state hold" in r.stdout, r.stdout
    assert "vehicle 2" not in r.stdout


@pytest.mark.skipif(shutil.which("tmux") is None, reason="tmux is not installed")
def test_watch_redraws_the_table_in_place_under_tmux(fleet, tmp_path):
    sock = f"flightd-test-{os.getpid()}-{time.monotonic_ns()}"
    cmd = [sys.executable, "-m", "flightd.cli", "ctl", "status", "--watch", *connect_args(fleet)]
    # the pane's own size decides the width, not a COLUMNS the test runner may export
    env_cmd = [
        "env",
        "-u",
        "COLUMNS",
        "-u",
        "LINES",
        f"PYTHONPATH={os.environ.get('PYTHONPATH', REPO)}",
        *cmd,
    ]

    def tmux(*a) -> str:
        return subprocess.run(["tmux", "-L", sock, *a], capture_output=True, text=True, timeout=10).stdout

    tmux("new-session", "-d", "-s", "watch", "-x", "200", "-y", "20", "-c", REPO, *env_cmd)
    tmux("set-option", "-t", "watch", "remain-on-exit", "on")  # a crash stays readable on the pane
    try:

        def screen() -> str:
            return tmux("capture-pane", "-p", "-t", "watch")

        def row_of(vid: int) -> list[str] | None:
            for line in screen().splitlines():
                cells = line.split()
                if len(cells) > 3 and cells[0] == str(vid):
                    return cells
            return None

        try:
            first = wait_until(lambda: row_of(1), 20.0, 0.1, "vehicle 1 in the watched table")
        except AssertionError as e:
            raise AssertionError(f"{e}; the pane shows:\n{screen()}") from None
        assert first[1] == "track" and wait_until(lambda: row_of(2), 5.0, 0.1)[1] == "ready"
        fleet[0].mission_state = "land"
        wait_until(lambda: (r := row_of(1)) and r[1] == "land", 10.0, 0.1, "the table to show the new state")
        # redrawn in place: one table on the screen, not one appended per refresh
        assert screen().count("flightd fleet:") == 1
    finally:
        tmux("kill-server")
