"""The figure writer produces the three PNGs from a trajectory."""

from __future__ import annotations

import numpy as np

from sim.scenario.plots import write_all
from tests.test_metrics import circle


def test_write_all_makes_three_pngs(tmp_path):
    t = np.linspace(0, 10, 301)
    traj = circle(3, t)
    paths = write_all(
        traj,
        str(tmp_path),
        target_distance_m=1.5,
        safety_distance_m=1.0,
        references={1: (t, traj.positions_m[1])},
        name="unit",
    )
    assert [p.split("/")[-1] for p in paths] == ["top_view.png", "xy_time.png", "distances.png"]
    for p in paths:
        with open(p, "rb") as f:
            head = f.read(8)
        assert head == b"\x89PNG\r\n\x1a\n"
        assert (tmp_path / p.split("/")[-1]).stat().st_size > 10_000
