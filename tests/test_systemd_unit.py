"""The templated unit systemd/flightd@.service, checked offline with systemd-analyze.

``systemd-analyze verify`` needs an instance name and a unit file it can read: the test copies the
template to ``<tmp>/flightd@3.service``. ``ExecStart`` is ``/usr/bin/env flightd ...``, so the
binary verify checks for is ``/usr/bin/env``, which exists on every system; the test also checks
a copy whose ExecStart binary does not exist is rejected, proving verify really checks.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

UNIT = Path(__file__).resolve().parent.parent / "systemd" / "flightd@.service"
ANALYZE = shutil.which("systemd-analyze")
#: The unit must score at or below this exposure (0 = locked down, 10 = unprotected; <= 3.9 "OK").
MAX_EXPOSURE = 2.5

pytestmark = pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze is not installed")


def _instance(tmp_path: Path, text: str | None = None) -> Path:
    p = tmp_path / "flightd@3.service"
    p.write_text(UNIT.read_text() if text is None else text)
    return p


def _run(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([ANALYZE, *args], cwd=cwd, capture_output=True, text=True, timeout=120)


def _settings() -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for line in UNIT.read_text().splitlines():
        line = line.strip()
        if line and not line.startswith(("#", "[")) and "=" in line:
            k, v = line.split("=", 1)
            out.setdefault(k, []).append(v)
    return out


def test_verify_passes(tmp_path):
    p = _instance(tmp_path)
    r = _run("verify", str(p), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "flightd@3.service" not in r.stderr, r.stderr  # no warnings about our unit


def test_verify_rejects_a_broken_copy(tmp_path):
    text = UNIT.read_text().replace("ExecStart=/usr/bin/env", "ExecStart=/nonexistent/flightd-binary")
    r = _run("verify", str(_instance(tmp_path, text)), cwd=tmp_path)
    assert r.returncode != 0
    assert "nonexistent" in r.stderr


def test_security_exposure_is_low(tmp_path):
    p = _instance(tmp_path)
    # --threshold is in tenths (0..100); systemd-analyze exits non-zero above it
    r = _run("security", "--offline=true", f"--threshold={round(MAX_EXPOSURE * 10)}", str(p), cwd=tmp_path)
    m = re.search(r"Overall exposure level for flightd@3\.service: (\d+\.\d+) (\w+)", r.stdout)
    assert m, r.stdout[-2000:] + r.stderr
    score, verdict = float(m.group(1)), m.group(2)
    assert score <= MAX_EXPOSURE, f"exposure {score} {verdict} > {MAX_EXPOSURE}"
    assert verdict in ("OK", "SAFE"), verdict
    assert r.returncode == 0, r.stderr


def test_required_settings_present():
    s = _settings()
    assert s["Type"] == ["notify"] and s["NotifyAccess"] == ["main"]
    assert s["ExecStart"][0].startswith("/usr/bin/env flightd run --config ")
    assert s["Environment"][0] == "FLIGHTD_CONFIG=/etc/flightd/%i.yaml"
    assert s["Restart"] == ["on-failure"] and s["KillMode"] == ["mixed"]
    assert int(s["TimeoutStopSec"][0].rstrip("s")) >= 60  # long enough to land
    assert s["WatchdogSec"]
    assert s["StateDirectory"] == ["flightd/%i"] and s["LogsDirectory"] == ["flightd/%i"]
    assert s["SupplementaryGroups"] == ["dialout"] and s["DynamicUser"] == ["yes"]
    assert set(s["RestrictAddressFamilies"][0].split()) == {"AF_UNIX", "AF_INET", "AF_INET6", "AF_NETLINK"}
    assert {"char-ttyACM rw", "char-ttyUSB rw", "char-ttyAMA rw"} <= set(s["DeviceAllow"])
    for key in ("ProtectSystem", "PrivateTmp", "NoNewPrivileges"):
        assert s[key] in (["strict"], ["yes"]), key
    assert "PrivateDevices" not in s and "PrivateNetwork" not in s  # would break serial / network



def test_unit_allows_the_real_time_priority_the_fleet_config_asks_for():
    import yaml

    s = _settings()
    with open(UNIT.parent.parent / "configs" / "fleet-sim.yaml") as f:
        prio = yaml.safe_load(f)["control"]["realtime_priority"]
    assert prio > 0
    assert s["RestrictRealtime"] == ["no"]
    assert int(s["LimitRTPRIO"][0]) >= prio + 1  # the control thread; Zenoh's threads run at prio + 1
    assert 0 < int(s["LimitRTTIME"][0]) <= 1_000_000  # a runaway real-time thread is stopped


def test_security_threshold_catches_an_unhardened_unit(tmp_path):
    bare = "[Service]\nType=notify\nExecStart=/usr/bin/env flightd run\n"
    r = _run("security", "--offline=true", f"--threshold={round(MAX_EXPOSURE * 10)}",
             str(_instance(tmp_path, bare)), cwd=tmp_path)
    m = re.search(r"Overall exposure level for flightd@3\.service: (\d+\.\d+)", r.stdout)
    assert m and float(m.group(1)) > MAX_EXPOSURE
    assert r.returncode != 0
