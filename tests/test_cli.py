"""The ``flightd`` command line as a real process: check, run (refusing bad configs), ctl, sim."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest
import yaml

from flightd.io import wire
from tests.helpers import free_tcp_port, free_udp_port, zenoh_endpoint, zenoh_peer_config

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def flightd(*args, timeout=60):
    return subprocess.run(
        [sys.executable, "-m", "flightd.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=REPO,
    )


def vehicle(vid=1, slot=0, peers=(), mav_port=None, z_port=None, **over):
    d = {
        "vehicle": {
            "id": vid,
            "mavlink_url": f"udpin://127.0.0.1:{mav_port or free_udp_port()}",
            "hover_thrust_norm": 0.49,
        },
        "zenoh": {"listen": [zenoh_endpoint(z_port or free_tcp_port())]},
        "peers": list(peers),
        "formation": {"slots": 1 + len(peers), "slot": slot},
    }
    for k, v in over.items():
        d.setdefault(k, {}).update(v) if isinstance(v, dict) else d.__setitem__(k, v)
    return d


def write(tmp_path, name, data):
    p = tmp_path / name
    p.write_text(yaml.safe_dump(data))
    return str(p)


def test_version_and_help():
    r = flightd("--version")
    assert r.returncode == 0 and r.stdout.startswith("flightd ")
    r = flightd("--help")
    assert r.returncode == 0 and all(w in r.stdout for w in ("run", "check", "ctl", "sim"))
    r = flightd()
    assert r.returncode == 2


def test_check_examples_ok():
    r = flightd("check", "configs/vehicle-sim-1.yaml", "configs/vehicle-sim-2.yaml")
    assert r.returncode == 0, r.stderr
    assert "OK (vehicle 1" in r.stdout and "OK (vehicle 2" in r.stdout


@pytest.mark.parametrize(
    "over, key, words",
    [
        ({"vehicle": {"hovr_thrust_norm": 0.5}}, "vehicle.hovr_thrust_norm", "unknown key"),  # unknown key
        ({"control": {"rate_hz": "fast"}}, "control.rate_hz", "expected a number"),  # wrong type
        ({"safety": {"max_tilt_deg": 95}}, "safety.max_tilt_deg", "<= 80"),  # out of range
        ({"control": {"a_xy": 1.0}}, "control", "Lyapunov condition a_xy > 2 k_bx b_xy"),  # gain condition
    ],
)
def test_check_bad_class_exit_2_with_key_path(tmp_path, over, key, words):
    path = write(tmp_path, "v.yaml", vehicle(**over))
    r = flightd("check", path)
    assert r.returncode == 2
    line = next((ln for ln in r.stderr.splitlines() if ln.startswith(f"{path}: {key}: ")), None)
    assert line is not None and words in line, r.stderr


def test_check_duplicate_slot_and_port_clash_across_files(tmp_path):
    mav, zp = free_udp_port(), free_tcp_port()
    a = write(tmp_path, "a.yaml", vehicle(1, 0, [2], mav_port=mav, z_port=zp))
    b = write(tmp_path, "b.yaml", vehicle(2, 0, [1], mav_port=mav, z_port=zp))
    r = flightd("check", a, b)
    assert r.returncode == 2
    assert f"{b}: formation.slot: duplicate slot 0" in r.stderr
    assert f"{b}: vehicle.mavlink_url: port clash" in r.stderr
    assert f"{b}: zenoh.listen[0]: port clash" in r.stderr


def test_run_refuses_invalid_config_with_the_same_messages(tmp_path):
    path = write(tmp_path, "v.yaml", vehicle(control={"rate_hz": -5}, safety={"failsafe": "panic"}))
    t0 = time.monotonic()
    r = flightd("run", "--config", path)
    assert r.returncode == 2 and time.monotonic() - t0 < 30
    assert f"{path}: control.rate_hz: must be >= 20" in r.stderr
    assert f"{path}: safety.failsafe: must be one of land, hold" in r.stderr
    assert "refusing to start" in r.stderr
    assert flightd("check", path).stderr.splitlines()[:2] == r.stderr.splitlines()[:2]
    r = flightd("run", "--config", str(tmp_path / "nope.yaml"))
    assert r.returncode == 2 and "file not found" in r.stderr


def test_ctl_needs_an_endpoint_and_a_receiver():
    r = flightd("ctl", "land", "--vehicle", "1")
    assert r.returncode == 2 and "--connect" in r.stderr
    r = flightd("ctl", "land", "--vehicle", "0", "--connect", "tcp/127.0.0.1:1")
    assert r.returncode == 2
    r = flightd("ctl", "jump", "--all", "--connect", "tcp/127.0.0.1:1")
    assert r.returncode == 2
    # nobody there: exit 1 after the timeout, not a hang
    t0 = time.monotonic()
    r = flightd(
        "ctl", "land", "--vehicle", "1", "--connect", zenoh_endpoint(free_tcp_port()), "--timeout", "1"
    )
    assert r.returncode == 1 and "no receiver" in r.stderr and time.monotonic() - t0 < 20


@pytest.mark.parametrize(
    "target, key", [(["--vehicle", "3"], "flightd/3/cmd"), (["--all"], "flightd/all/cmd")]
)
def test_ctl_delivers_the_command(target, key):
    from flightd.io.bus import Bus

    port = free_tcp_port()
    with Bus.open(zenoh_peer_config(port)) as bus:
        got = []
        bus.session.declare_subscriber(key, lambda s: got.append(bytes(s.payload.to_bytes())))
        r = flightd("ctl", "hold", *target, "--connect", zenoh_endpoint(port), "--timeout", "10")
        assert r.returncode == 0, r.stderr
        deadline = time.monotonic() + 5
        while not got and time.monotonic() < deadline:
            time.sleep(0.02)
    cmds = [wire.decode_command(p) for p in got]
    assert cmds and all(c.command == "hold" and c.sender == "flightd-ctl" for c in cmds)
    assert len({c.seq for c in cmds}) == 1  # repeats of one command, dropped as duplicates by the daemon


def test_sim_subcommand_dispatches_to_the_scenario_runner():
    r = flightd("sim", "--help")
    assert r.returncode == 0
    assert r.stdout.startswith("usage: flightd sim ")  # the mission runner's own parser


@pytest.mark.parametrize("missing", ["matplotlib", "pymavlink"])
def test_sim_without_the_simulator_extra_says_what_to_install(tmp_path, missing):
    """As after ``pip install .`` without ``[sim]``: a ``sitecustomize`` makes ``missing``
    unimportable (``None`` in ``sys.modules`` is what the import system reports as not found),
    and ``flightd sim`` prints one line naming the extra and exits 2, before starting anything."""
    (tmp_path / "sitecustomize.py").write_text(f"import sys\nsys.modules[{missing!r}] = None\n")
    env = dict(
        os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path), REPO, os.environ.get("PYTHONPATH", "")])
    )
    out_dir = tmp_path / "run"
    probe = subprocess.run(
        [sys.executable, "-c", f"import {missing}"], capture_output=True, text=True, timeout=60, env=env
    )
    assert probe.returncode != 0  # the stand-in for an uninstalled package works
    r = subprocess.run(
        [sys.executable, "-m", "flightd.cli", "sim", "--out", str(out_dir)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO,
        env=env,
    )
    assert r.returncode == 2
    assert r.stdout == ""
    lines = r.stderr.splitlines()
    assert lines == [
        f"flightd sim needs the simulator extra ({missing} is missing): pip install 'flightd[sim]'"
    ]
    assert not out_dir.exists()  # nothing was started or written


def test_check_prints_warnings_and_still_passes(tmp_path):
    path = write(tmp_path, "v.yaml", vehicle(control={"k_t": [1.0, 1.2, 1.0]}))
    r = flightd("check", path)
    assert r.returncode == 0, r.stderr
    assert f"{path}: OK (vehicle 1" in r.stdout
    line = next(
        (ln for ln in r.stderr.splitlines() if ln.startswith(f"{path}: control.k_t: warning: ")), None
    )
    assert line is not None and "ellipse" in line, r.stderr


def test_check_warns_of_a_mavlink_link_beyond_loopback(tmp_path):
    """An autopilot link that listens on every interface is allowed (exit 0) but named."""
    f = write(tmp_path, "v.yaml", vehicle(vehicle={"mavlink_url": f"udpin://0.0.0.0:{free_udp_port()}"}))
    r = flightd("check", f)
    assert r.returncode == 0, r.stderr
    assert f"{f}: vehicle.mavlink_url: warning:" in r.stderr and "not loopback" in r.stderr


def test_check_names_a_missing_tls_file_of_the_zenoh_config(tmp_path):
    """The Zenoh config file's TLS files are checked by ``flightd check``: the shipped secure
    client config points at /etc/flightd/tls, which does not exist here."""
    client = os.path.join(REPO, "configs", "zenoh", "client-secure.json5")
    f = write(tmp_path, "v.yaml", vehicle(zenoh={"listen": [], "config_file": client}))
    r = flightd("check", f)
    assert r.returncode == 2, r.stdout + r.stderr
    assert f"{f}: zenoh.config_file (transport/link/tls/" in r.stderr and "file not found" in r.stderr
