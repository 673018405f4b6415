"""SIM.yaml parsing (defaults, every problem named by its key) and the flightd-sim process
contract: READY line, URLs printed, clean exit on SIGTERM / SIGINT, exit 2 on a bad config."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from flightd.errors import ConfigError
from sim.cli import SimProcess
from sim.config import load_config, parse_config
from tests.helpers import free_tcp_port, free_udp_port

REPO = Path(__file__).resolve().parents[1]


def test_defaults_one_px4_vehicle_on_sitl_ports():
    cfg = load_config(None)
    assert len(cfg.vehicles) == 1
    v = cfg.vehicles[0]
    assert (v.flavour, v.sysid, v.mavlink_port, v.mavlink_local_port) == ("px4", 1, 14540, 14580)
    assert v.mavsdk_url == "udpin://127.0.0.1:14540"
    assert v.estimate == "truth" and v.body == "uav1"
    assert cfg.physics_hz >= 500
    assert cfg.zenoh.mode == "peer" and cfg.zenoh.listen == ["tcp/127.0.0.1:7447"] and not cfg.zenoh.multicast
    assert (
        cfg.mocap.enabled
        and cfg.mocap.rate_hz == 120.0
        and cfg.mocap.key_for("target") == "mocap/target/pose"
    )
    assert cfg.target["kind"] == "static"
    many = parse_config({"vehicles": [{}, {"flavour": "ardupilot"}, {}]})
    assert [(v.sysid, v.mavlink_port, v.mavlink_local_port) for v in many.vehicles] == [
        (1, 14540, 14580),
        (2, 14541, 14581),
        (3, 14542, 14582),
    ]
    assert many.vehicles[1].flavour == "ardupilot"


def test_example_config_is_valid():
    cfg = load_config(REPO / "configs" / "sim-default.yaml")
    assert [v.flavour for v in cfg.vehicles] == ["px4", "ardupilot"]
    assert cfg.vehicles[0].params == {"COM_OF_LOSS_T": 1.0, "COM_OBL_RC_ACT": 4}
    assert cfg.vehicles[1].params["GUID_OPTIONS"] == 8


BAD = [
    ({"phyiscs_hz": 500}, "phyiscs_hz", "unknown key"),
    ({"physics_hz": 100}, "physics_hz", ">= 500"),
    ({"realtime_priority": 100}, "realtime_priority", "[0, 99]"),
    ({"realtime_priority": "high"}, "realtime_priority", "integer"),
    ({"vehicles": []}, "vehicles", "non-empty"),
    ({"vehicles": [{"flavour": "betaflight"}]}, "vehicles[0].flavour", "px4, ardupilot"),
    ({"vehicles": [{"estimate": "gps"}]}, "vehicles[0].estimate", "truth, vision"),
    ({"vehicles": [{"start_enu_m": [0, 0, -1]}]}, "vehicles[0].start_enu_m", ">= 0"),
    ({"vehicles": [{"start_enu_m": [0, 0]}]}, "vehicles[0].start_enu_m", "3 numbers"),
    ({"vehicles": [{"params": {"COM_OBL_RC_ACT": 9}}]}, "vehicles[0].params.COM_OBL_RC_ACT", "outside"),
    ({"vehicles": [{"params": {"GUID_OPTIONS": 8}}]}, "vehicles[0].params.GUID_OPTIONS", "unknown key"),
    (
        {"vehicles": [{"flavour": "ardupilot", "params": {"GUID_TIMEOUT": "x"}}]},
        "params.GUID_TIMEOUT",
        "number",
    ),
    ({"vehicles": [{}, {"sysid": 1}]}, "vehicles[1].sysid", "already used"),
    ({"vehicles": [{}, {"mavlink_port": 14540}]}, "vehicles[1].mavlink_port", "already used"),
    ({"vehicles": [{"airframe": {"max_thrust_n": 5.0}}]}, "vehicles[0].airframe.max_thrust_n", "cannot lift"),
    ({"vehicles": [{"telemetry_hz": {"ATTITUDE": -1}}]}, "vehicles[0].telemetry_hz.ATTITUDE", ">= 0"),
    ({"vehicles": [{"telemetry_hz": {"GPS_RAW_INT": 5}}]}, "vehicles[0].telemetry_hz.GPS_RAW_INT", "unknown"),
    ({"mocap": {"rate_hz": 0}}, "mocap.rate_hz", "> 0"),
    ({"mocap": {"key": "mocap/pose"}}, "mocap.key", "{body}"),
    ({"mocap": {"freezes": [{"t_s": 1}]}}, "mocap.freezes[0]", "duration_s"),
    ({"zenoh": {"listen": ["localhost"]}}, "zenoh.listen[0]", "tcp/127.0.0.1"),
    ({"zenoh": {"mode": "broker"}}, "zenoh.mode", "peer"),
    ({"zenoh": {"config_file": "no-such.json5"}}, "zenoh.config_file", "file not found"),
    ({"target": {"kind": "ufo"}}, "target", "kind"),
    ({"disturbances": [{"kind": "push", "t_s": 1}]}, "disturbances", "vehicle_id"),
    ({"truth_csv": {"rate_hz": 10}}, "truth_csv.rate_hz", ">= 50"),
    ({"seed": True}, "seed", "integer"),
]


def test_zenoh_config_file_is_relative_to_the_yaml(tmp_path):
    (tmp_path / "z.json5").write_text('{ mode: "client" }')
    sim_yaml = tmp_path / "sim.yaml"
    sim_yaml.write_text(yaml.safe_dump({"zenoh": {"mode": "client", "listen": [], "config_file": "z.json5"}}))
    assert load_config(sim_yaml).zenoh.config_file == str(tmp_path / "z.json5")


@pytest.mark.parametrize(("raw", "key", "fragment"), BAD)
def test_bad_config_names_the_key(raw, key, fragment):
    with pytest.raises(ConfigError) as e:
        parse_config(raw, "SIM.yaml")
    keys = [k for _, k, _ in e.value.problems]
    assert any(key in k for k in keys), e.value.problems
    text = str(e.value)
    assert fragment in text and "SIM.yaml" in text


def test_all_problems_are_reported_together():
    with pytest.raises(ConfigError) as e:
        parse_config({"physics_hz": 1, "vehicles": [{"flavour": "x", "estimate": "y"}], "bogus": 1})
    keys = {k for _, k, _ in e.value.problems}
    assert {"physics_hz", "vehicles[0].flavour", "vehicles[0].estimate", "bogus"} <= keys


def test_unreadable_and_invalid_yaml(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.yaml")
    p = tmp_path / "bad.yaml"
    p.write_text("vehicles: [\n")
    with pytest.raises(ConfigError, match="invalid YAML"):
        load_config(p)
    p.write_text("- just\n- a list\n")
    with pytest.raises(ConfigError, match="mapping"):
        load_config(p)


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "sim.cli", *args], capture_output=True, text=True, timeout=60, cwd=REPO
    )


def test_cli_bad_config_exits_2_naming_the_key(tmp_path):
    p = tmp_path / "sim.yaml"
    p.write_text(yaml.safe_dump({"vehicles": [{"flavour": "px5"}]}))
    r = _cli("--config", str(p))
    assert r.returncode == 2
    assert "vehicles[0].flavour" in r.stderr and "px5" in r.stderr
    assert "READY" not in r.stdout
    r = _cli("--config", str(tmp_path / "nope.yaml"))
    assert r.returncode == 2 and "cannot read" in r.stderr


def _small_cfg() -> dict:
    return {
        "vehicles": [
            {"mavlink_port": free_udp_port(), "mavlink_local_port": free_udp_port()},
            {"flavour": "ardupilot", "mavlink_port": free_udp_port(), "mavlink_local_port": free_udp_port()},
        ],
        "zenoh": {"listen": [f"tcp/127.0.0.1:{free_tcp_port()}"]},
    }


@pytest.mark.fullstack
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_cli_prints_urls_ready_and_stops_cleanly(tmp_path, sig):
    cfg = _small_cfg()
    p = SimProcess(cfg, tmp_path).start()
    try:
        out = p.output()
        for v in cfg["vehicles"]:
            assert f"udpin://127.0.0.1:{v['mavlink_port']}" in out
        assert "mocap/uav1/pose" in out and "mocap/uav2/pose" in out and "mocap/target/pose" in out
        assert "sim/1/cmd" in out and "sim/status" in out
        p.proc.send_signal(sig)
        assert p.proc.wait(15) == 0, p.output()
        assert "STOPPED" in p.output() and "Traceback" not in p.output()
    finally:
        p.stop()


@pytest.mark.fullstack
def test_cli_port_in_use_exits_3(tmp_path):
    cfg = _small_cfg()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", cfg["vehicles"][1]["mavlink_local_port"]))
        with pytest.raises(RuntimeError, match="exited with 3"):
            SimProcess(cfg, tmp_path).start()
