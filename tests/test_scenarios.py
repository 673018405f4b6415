"""Full-stack missions: `flightd sim` runs the simulator and one `flightd run` per vehicle.

Shortened versions of the paper's 6.1 (static target) and 6.2 (moving target). Each test runs
the real command as a process and then checks its outputs: exit status, metrics.json against
the scenario's thresholds, truth.csv, the flight logs and the figures.
"""

from __future__ import annotations

import csv
import glob
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from sim.scenario import metrics as mx
from sim.scenario.runner import read_truth

pytestmark = pytest.mark.fullstack
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_mission(scenario: str, out_dir: str, duration_s: float) -> tuple[subprocess.CompletedProcess, dict]:
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "flightd.cli",
            "sim",
            os.path.join(ROOT, "configs", scenario),
            "--out",
            out_dir,
            "--duration",
            str(duration_s),
        ],
        capture_output=True,
        text=True,
        timeout=420,
        cwd=ROOT,
    )
    path = os.path.join(out_dir, "metrics.json")
    assert os.path.exists(path), f"no metrics.json\nstdout:\n{r.stdout[-3000:]}\nstderr:\n{r.stderr[-3000:]}"
    with open(path, encoding="utf-8") as f:
        return r, json.load(f)


def check_common(r, m: dict, out_dir: str, n: int, rms_max: float):
    assert m["passed"], f"failures: {m['failures']}\n{r.stdout[-2000:]}"
    assert r.returncode == 0
    assert m["vehicles"] == n
    assert m["settle_time_s"] is not None
    assert m["target_distance_rms_m"] <= rms_max
    assert m["spacing_error_max_deg"] <= 10.0
    assert m["max_heading_error_deg"] <= 15.0
    assert m["min_separation_m"] > m["criteria"]["safety_distance_m"]
    assert m["control_bound_violations"] == 0
    assert m["collisions"] == 0
    assert all(code == 0 for code in m["exit_codes"].values()), m["exit_codes"]
    for name in ("top_view.png", "xy_time.png", "distances.png"):
        assert os.path.getsize(os.path.join(out_dir, name)) > 10_000
    for vid in range(1, n + 1):
        assert glob.glob(os.path.join(out_dir, f"uav{vid}", "*.mcap")), f"no flight log for uav{vid}"
    assert os.path.getsize(os.path.join(out_dir, "mission.mcap")) > 10_000
    # the progress lines and the summary table went to stdout
    assert "formation error" in r.stdout and "passed" in r.stdout
    # truth.csv: every body, ENU, at >= 50 Hz
    with open(os.path.join(out_dir, "truth.csv"), encoding="utf-8") as f:
        rows = list(csv.DictReader(f))  # a plain CSV; its epoch is in truth.json and metrics.json
    assert list(rows[0]) == ["t_s", "body", "x_m", "y_m", "z_m", "qw", "qx", "qy", "qz"]
    bodies = {row["body"] for row in rows}
    assert bodies == {"target"} | {f"uav{i}" for i in range(1, n + 1)}
    t = np.array([float(row["t_s"]) for row in rows if row["body"] == "uav1"])
    assert np.median(np.diff(t)) <= 1 / 50 + 1e-6


def test_static_target_two_drones(tmp_path):
    out = str(tmp_path / "static")
    r, m = run_mission("static-target.yaml", out, 25)
    check_common(r, m, out, 2, 0.15)
    # The scenario's own pass line is 0.15 m; the planner's radial trim holds the vehicles much
    # closer (measured 0.038 m over 25 s, 0.030 m over 40 s). Fed its reference instead of the
    # measured position, the trim does nothing: 0.057 m.
    assert m["target_distance_rms_m"] <= 0.05
    # opposite sides and circling counter-clockwise at the commanded rate (full stack: eq. 23
    # slows it by the formation error; measured 4 % slow)
    assert m["pair_distance_rms_m"] <= 0.2
    assert m["circling_rate_rad_s"] == pytest.approx(m["circling_rate_cmd_rad_s"], rel=0.1)


def test_moving_target_circling_pauses_and_resumes(tmp_path):
    out = str(tmp_path / "moving")
    # The target starts at a fixed simulator time (25 s) and stops about 13.5 s later; the
    # surround phase is counted from tracking, which takeoff reaches 5-10 s into the record. 50 s
    # of it leave >= 8 s of circling after the target has stopped and the formation re-formed.
    r, m = run_mission("moving-target.yaml", out, 50)
    check_common(r, m, out, 2, 0.4)
    table, _ = read_truth(os.path.join(out, "truth.csv"))
    traj = mx.trajectories_from_truth(table, {1: "uav1", 2: "uav2"})
    speed = np.linalg.norm(np.gradient(traj.target_m[:, :2], traj.t_s, axis=0), axis=1)
    moving = speed > 0.2
    assert moving.any(), "the target never moved"
    t_stop = traj.t_s[np.flatnonzero(moving)[-1]]
    # the formation followed the target: distance error bounded while it moved
    err = np.abs(mx.target_distances_m(traj) - 1.5)
    assert np.max(err[:, moving]) < 0.5
    rate = np.gradient(np.unwrap(mx.bearings_rad(traj), axis=1), traj.t_s, axis=1).mean(axis=0)
    during = rate[moving].mean()
    # until the land command (the end of the evaluation window), not a guess at the landing time
    t_land = m["window_s"][1]
    after_sel = (traj.t_s > t_stop + 8.0) & (traj.t_s < t_land)
    t_after = traj.t_s[after_sel]
    assert t_after.size and t_after[-1] - t_after[0] >= 4.0, (
        f"under 4 s of record between the re-forming ({t_stop + 8.0:.1f} s) "
        f"and the land command ({t_land:.1f} s)"
    )
    after = rate[after_sel]
    # circling pauses (slows to under half its rate) while the target moves, and resumes after
    assert after.mean() == pytest.approx(0.3, rel=0.2), f"circling did not resume: {after.mean():.3f} rad/s"
    assert during < 0.5 * after.mean(), f"circling did not pause: {during:.3f} rad/s while the target moved"
    assert not math.isnan(m["circling_rate_rad_s"])
