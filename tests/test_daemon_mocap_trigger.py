"""The control loop phase-locked to own mocap (``control.trigger: mocap``), full stack.

One daemon against the simulator with 100 Hz mocap, at real-time priority where the machine
allows it: it flies the whole mission on the locked schedule (take-off, hold within 0.1 m of
z_d, SIGTERM lands and exits 0), and its ticks take
the sample that has just arrived: the median arrival-to-setpoint latency is a fraction of the
10 ms period (a free 100 Hz timer gives about half a period). The schedule's own arithmetic is
tested in test_schedule.py; the latency and jitter targets are measured by
benchmarks/bench_daemon.py.
"""

from __future__ import annotations

import json
import re
import time

import numpy as np
import pytest

from sim.scenario.stack import Stack

pytestmark = pytest.mark.fullstack

Z_D = 1.2


def test_mocap_locked_loop_flies_and_takes_fresh_samples(tmp_path):
    with Stack(
        str(tmp_path),
        [{"flavour": "px4", "start_enu_m": [1.0, 0.5, 0.0]}],
        sim_cfg={"mocap": {"rate_hz": 100.0}},
        vehicle_cfg={
            "formation": {"altitude_m": Z_D},
            "mission": {"autostart": True},
            "control": {"trigger": "mocap", "mocap_window_ms": 1.5, "realtime_priority": 15},
        },
    ) as s:
        s.start()
        st = s.wait_mission(1, "track", 90)
        assert st.armed and st.flight_mode == "OFFBOARD"
        # the take-off transient is over: at z_d and no longer climbing or sinking
        s.wait(
            lambda: abs((v := s.state(1)).position_m[2] - Z_D) <= 0.03 and abs(v.velocity_m_s[2]) < 0.03,
            30,
            "settled at z_d",
        )
        zs = []
        t_end = time.monotonic() + 3.0
        while time.monotonic() < t_end:
            zs.append(s.state(1).position_m[2])
            time.sleep(0.05)
        assert np.all(np.abs(np.array(zs) - Z_D) <= 0.1), (min(zs), max(zs))
        assert s.stop_daemon(1, timeout_s=90) == 0
        text = s.daemons[1].text()
    assert "mission disarm -> landed" in text
    # real-time priority: the whole process, or a warning naming the refusal (not a crash)
    if "SCHED_FIFO 5 for the process's threads" in text:
        assert "control thread SCHED_FIFO priority 15" in text
        assert re.search(r"SCHED_FIFO 16 for Zenoh threads \[.*'rx-", text), text[-3000:]
    else:
        assert "refused" in text and "running at normal priority" in text, text[-3000:]
    m = re.findall(r"vehicle 1 timing: (\{.*\})", text)
    assert m, text[-2000:]
    timing = json.loads(m[-1].replace("NaN", "null"))
    assert timing["ticks"] > 100
    assert timing["window_hits"] > timing["window_misses"], timing
    # the hold in force: the adaptive one (default budget) never leaves [-window, configured hold]
    assert -1.5 <= timing["hold_ms"] <= 1.0, timing
    assert timing["latency_p50_ms"] < 3.0, timing
    # still a 100 Hz loop: the schedule follows the stream's phase, not its own rate
    assert timing["period_mean_ms"] == pytest.approx(10.0, abs=0.2), timing
