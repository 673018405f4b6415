"""Flight logs and ``mission.mcap`` that open in Foxglove's 3D panel; ``flightd sim``'s outputs
for people's tools (plain truth.csv, greppable progress, the in-place line on a terminal).

Every MCAP is read back with the ``mcap`` package's reader: each channel has a known JSON schema,
and each message validates against its channel's schema (``jsonschema``)."""

from __future__ import annotations

import csv
import json
import math
import os
import re
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest
from mcap.reader import make_reader

from flightd.io import foxglove_schemas as fx
from flightd.io.flightlog import FlightLog, read_messages
from flightd.vehicle.outputs import seen_scene
from flightd.vehicle.state import PeerInfo

jsonschema = pytest.importorskip("jsonschema")
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
T0_NS = 1_700_000_000_000_000_000


def read_mcap(path: str) -> dict[str, tuple[str, list[tuple[int, dict]]]]:
    """topic → (schema name, [(log_time_ns, message)]), every message validated against the JSON
    schema its channel carries; fails on any channel without a known JSON schema."""
    out: dict[str, tuple[str, list]] = {}
    validators = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None, f"{path}: no summary (not closed?)"
        for ch in summary.channels.values():
            sc = summary.schemas.get(ch.schema_id)
            assert sc is not None, f"{path}: channel {ch.topic} has no schema"
            assert sc.encoding == "jsonschema" and ch.message_encoding == "json", (ch.topic, sc.encoding)
            assert sc.name in fx.SCHEMA_NAMES or sc.name.startswith("flightd."), (ch.topic, sc.name)
            schema = json.loads(sc.data)
            if sc.name in fx.SCHEMA_NAMES:
                assert schema == fx.schema(sc.name), f"{ch.topic}: not the published {sc.name} schema"
            cls = jsonschema.validators.validator_for(schema)
            cls.check_schema(schema)
            validators[ch.id] = cls(schema)
            out[ch.topic] = (sc.name, [])
        for _sc, ch, msg in reader.iter_messages(log_time_order=True):
            obj = json.loads(msg.data)
            validators[ch.id].validate(obj)
            out[ch.topic][1].append((msg.log_time, obj))
    return out


# ---- the message builders and the flight log (no processes) ----------------------------------


def test_builders_validate_and_a_broken_message_does_not():
    tf = fx.frame_transform(T0_NS + 5, "world", "uav1", [1.0, 2.0, 3.0], fx.yaw_quat(math.pi / 2))
    v = jsonschema.Draft202012Validator(fx.schema("foxglove.FrameTransform"))
    v.validate(tf)
    assert tf["timestamp"] == {"sec": 1_700_000_000, "nsec": 5}
    # flightd's [w, x, y, z] becomes Foxglove's {x, y, z, w}: a quarter turn about ENU z
    assert tf["rotation"]["z"] == pytest.approx(math.sqrt(0.5)) == tf["rotation"]["w"]
    broken = dict(tf)
    del broken["child_frame_id"]
    assert not v.is_valid(broken)
    scene = seen_scene(
        T0_NS,
        np.array([0.5, 0.0, 0.0]),
        False,
        {2: PeerInfo(2, np.array([1.0, 1.0, 1.5]), True, "track"), 3: PeerInfo(3)},
        {2: np.array([1.0, 1.0, 1.5])},
        {},
        1.0,
    )
    jsonschema.Draft202012Validator(fx.schema("foxglove.SceneUpdate")).validate(scene)
    assert [e["id"] for e in scene["entities"]] == ["target", "peer2"]  # peer 3 never heard: not drawn


def test_flight_log_well_known_topics_read_back(tmp_path):
    path = tmp_path / "f.mcap"
    with FlightLog(path) as fl:
        for k in range(5):
            t = T0_NS + k * 100_000_000
            fl.log("/tf", t, fx.frame_transform(t, "world", "uav1", [k, 0.0, 1.0], (1.0, 0.0, 0.0, 0.0)))
            fl.log("/reference", t, fx.pose_in_frame(t, "world", [k, 0.5, 1.0], fx.yaw_quat(0.1)))
        fl.log("/scene", T0_NS, seen_scene(T0_NS, [0.0, 0.0, 0.0], True, {}, {}, {}, 1.0))
        fl.log("/state", T0_NS, {"mission_state": "track"})
    got = read_mcap(str(path))
    assert got["/tf"][0] == "foxglove.FrameTransform"
    assert got["/reference"][0] == "foxglove.PoseInFrame"
    assert got["/scene"][0] == "foxglove.SceneUpdate"
    assert [m["translation"]["x"] for _, m in got["/tf"][1]] == [0, 1, 2, 3, 4]
    assert got["/scene"][1][0][1]["entities"][0]["texts"][0]["text"] == "target (lost)"


# ---- the in-place progress line on a real terminal ---------------------------------------------


@pytest.mark.skipif(shutil.which("tmux") is None, reason="tmux is not installed (apt-get install tmux)")
def test_progress_updates_one_line_in_place_on_a_terminal(tmp_path):
    script = tmp_path / "progress.py"
    script.write_text(
        "import sys, time\n"
        "from sim.scenario.progress import Progress, status_line\n"
        "p = Progress()\n"
        "assert p.interactive, 'stdout is not a terminal'\n"
        "p.message('[flightd sim] all 2 vehicles ready: start')\n"
        "for k in range(40):\n"
        "    p.status(status_line(k * 0.5, {1: 'track', 2: 'track'}, 0.01 * k, remaining_s=20 - k * 0.5,\n"
        "                         phase='surround', interactive=True))\n"
        "    time.sleep(0.05)\n"
        "p.message('[flightd sim] land')\n"
        "p.close()\n"
        "print('DONE')\n"
        "time.sleep(30)\n"
    )
    sock = str(tmp_path / "tmux.sock")
    env = {**os.environ, "PYTHONPATH": ROOT + os.pathsep + os.environ.get("PYTHONPATH", "")}
    # the pane's own size, not one inherited from the test runner's environment
    env.pop("COLUMNS", None)
    env.pop("LINES", None)
    subprocess.run(
        ["tmux", "-S", sock, "new-session", "-d", "-x", "120", "-y", "20", f"{sys.executable} {script}"],
        check=True,
        env=env,
    )
    try:
        deadline = time.monotonic() + 30
        screen = ""
        while time.monotonic() < deadline:
            screen = subprocess.run(
                ["tmux", "-S", sock, "capture-pane", "-p"], capture_output=True, text=True, check=True
            ).stdout
            if "DONE" in screen:
                break
            time.sleep(0.1)
        assert "DONE" in screen, screen
    finally:
        subprocess.run(["tmux", "-S", sock, "kill-server"], check=False)
    lines = [ln for ln in screen.splitlines() if ln.strip()]
    # 40 updates, one line on screen: the last one, between the two messages
    assert len(lines) == 4, lines
    assert lines[0] == "[flightd sim] all 2 vehicles ready: start"
    assert re.fullmatch(
        r"\[flightd sim\] surround t=\s*19\.5 s\s+0\.5 s left  uav1:track  uav2:track"
        r"  formation error 0\.39 m",
        lines[1],
    ), lines
    assert lines[2:] == ["[flightd sim] land", "DONE"]


def test_progress_off_a_terminal_is_one_plain_line_per_call():
    import io

    from sim.scenario.progress import Progress, status_line

    buf = io.StringIO()
    p = Progress(buf)
    assert not p.interactive and p.status_period_s == 1.0
    for k in range(3):
        p.status(status_line(float(k), {1: "track", 2: None}, 0.05))
    p.message("[flightd sim] land")
    p.close()
    assert buf.getvalue() == (
        "[flightd sim] t=   0.0 s  uav1:track  uav2:?  formation error 0.05 m\n"
        "[flightd sim] t=   1.0 s  uav1:track  uav2:?  formation error 0.05 m\n"
        "[flightd sim] t=   2.0 s  uav1:track  uav2:?  formation error 0.05 m\n"
        "[flightd sim] land\n"
    )


# ---- one short `flightd sim` -------------------------------------------------------------------


@pytest.fixture(scope="module")
def mission(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("mission") / "run")
    r = subprocess.run(
        [sys.executable, "-m", "flightd.cli", "sim", "--duration", "6", "--out", out],
        capture_output=True,
        text=True,
        timeout=420,
        cwd=ROOT,
    )
    assert r.returncode == 0, f"stdout:\n{r.stdout[-3000:]}\nstderr:\n{r.stderr[-3000:]}"
    return out, r


@pytest.mark.fullstack
def test_each_flight_log_opens_in_the_3d_panel(mission):
    out, _ = mission
    for vid, peer in ((1, 2), (2, 1)):
        paths = sorted(os.path.join(out, f"uav{vid}", n) for n in os.listdir(os.path.join(out, f"uav{vid}")))
        assert len(paths) >= 2, paths  # 00: on the ground before arming; 01: the flight
        tf, ref, scene = [], [], []
        for p in paths:
            got = read_mcap(p)
            # the cut-tolerant reader sees the same messages as the indexed one
            assert sum(len(v[1]) for v in got.values()) == sum(1 for _ in read_messages(p))
            tf += [m for _, m in got["/tf"][1]]
            ref += [m for _, m in got["/reference"][1]]
            scene += [m for _, m in got["/scene"][1]]
        assert len(tf) > 50 and len(ref) > 20 and len(scene) > 10
        assert {(m["parent_frame_id"], m["child_frame_id"]) for m in tf} == {("world", f"uav{vid}")}
        assert max(m["translation"]["z"] for m in tf) > 1.0  # it flew
        ids = {e["id"] for m in scene for e in m["entities"]}
        assert {"target", f"peer{peer}"} <= ids


@pytest.mark.fullstack
def test_mission_mcap_has_the_fleet_and_the_truth(mission):
    out, _ = mission
    m = json.load(open(os.path.join(out, "metrics.json"), encoding="utf-8"))
    assert m["mission_log"] == "mission.mcap"
    got = read_mcap(os.path.join(out, "mission.mcap"))
    for vid in (1, 2):
        for topic, name in (("tf", "foxglove.FrameTransform"), ("state", "flightd.VehicleState")):
            assert got[f"/uav{vid}/{topic}"][0] == name
            assert got[f"/uav{vid}/{topic}"][1], topic
    assert got["/truth/tf"][0] == "foxglove.FrameTransforms"
    assert got["/truth/scene"][0] == "foxglove.SceneUpdate"
    children = {t["child_frame_id"] for _, msg in got["/truth/tf"][1] for t in msg["transforms"]}
    assert children == {"truth/uav1", "truth/uav2", "truth/target"}
    ents = {e["id"] for _, msg in got["/truth/scene"][1] for e in msg["entities"]}
    assert {"model/uav1", "model/uav2", "model/target", "trail/uav1"} <= ents
    # the daemon's own pose and the truth agree (the simulator's mocap is the truth here): at each
    # of uav1's /tf records, the truth's position at the same Unix time
    truth_t = np.array([t for t, _ in got["/truth/tf"][1]])
    truth_p = np.array(
        [
            [
                next(tr for tr in msg["transforms"] if tr["child_frame_id"] == "truth/uav1")["translation"][k]
                for k in "xyz"
            ]
            for _, msg in got["/truth/tf"][1]
        ]
    )
    own = [(t, msg["translation"]) for t, msg in got["/uav1/tf"][1] if truth_t[0] <= t <= truth_t[-1]]
    assert len(own) > 50
    err = [
        np.linalg.norm([tr[k] - np.interp(t, truth_t, truth_p[:, i]) for i, k in enumerate("xyz")])
        for t, tr in own
    ]
    # 25 Hz truth, interpolated, against mocap-rate poses of a vehicle flying at up to ~1 m/s
    assert np.median(err) < 0.03, np.median(err)


@pytest.mark.fullstack
def test_truth_csv_is_plain_and_its_epoch_is_in_the_sidecar(mission):
    out, _ = mission
    pandas = pytest.importorskip("pandas")
    path = os.path.join(out, "truth.csv")
    df = pandas.read_csv(path)
    cols = ["t_s", "body", "x_m", "y_m", "z_m", "qw", "qx", "qy", "qz"]
    assert list(df.columns) == cols
    assert set(df["body"]) == {"uav1", "uav2", "target"}
    assert df["z_m"].dtype.kind == "f" and df["z_m"].max() > 1.0
    with open(path, encoding="utf-8") as f:
        first = next(csv.DictReader(f))
    assert list(first) == cols and float(first["t_s"]) == 0.0
    m = json.load(open(os.path.join(out, "metrics.json"), encoding="utf-8"))
    meta = json.load(open(os.path.join(out, "truth.json"), encoding="utf-8"))
    assert m["truth"]["wall_epoch_s"] == meta["wall_epoch_s"]
    assert m["truth"]["frame"] == "ENU" and meta["quaternion"].startswith("wxyz")
    # the epoch is the simulator's clock: the run happened within the last hour
    assert 0 < time.time() - meta["wall_epoch_s"] < 3600


@pytest.mark.fullstack
def test_progress_off_a_terminal_stays_greppable(mission):
    _, r = mission
    assert "\r" not in r.stdout and "\x1b" not in r.stdout
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("[flightd sim] t=")]
    assert len(lines) >= 5
    pat = re.compile(r"\[flightd sim\] t=\s*\d+\.\d s  uav1:\w+  uav2:\w+(  formation error \d+\.\d\d m)?")
    assert all(pat.fullmatch(ln) for ln in lines), lines
    assert any("formation error" in ln for ln in lines)
