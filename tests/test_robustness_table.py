"""The robustness table's margins (benchmarks/robustness.py), pure: no flight is flown."""

from __future__ import annotations

import os
import sys

import pytest

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks"))

import robustness

CRITERIA = {
    "target_distance_rms_max_m": 0.15,
    "spacing_tol_deg": 10,
    "heading_error_max_deg": 15,
    "settle_spacing_tol_deg": 10,
    "max_settle_time_s": None,
    "circling_rate_tol_frac": None,
    "altitude_error_max_m": None,
    "safety_distance_m": 1.0,
}


def _cell(**over):
    c = {
        "scenario": "static-target",
        "variant": "nominal",
        "passed": True,
        "target_distance_rms_m": 0.03,
        "min_separation_m": 2.8,
        "settle_time_s": 1.8,
        "circling_rate_rad_s": 0.29,
        "circling_rate_cmd_rad_s": 0.3,
        "spacing_error_max_deg": 9.9,
        "max_heading_error_deg": 8.0,
        "altitude_error_max_m": 0.05,
        "criteria": dict(CRITERIA),
        "failures": [],
    }
    c.update(over)
    return c


def test_closest_criterion_is_the_largest_share_of_its_limit():
    text, used = robustness.closest_criterion(_cell())
    # spacing 9.9 of 10 is implied by settling (same tolerance), so the heading is the margin
    assert text.startswith("heading error") and used == pytest.approx(8.0 / 15.0)
    text, used = robustness.closest_criterion(_cell(target_distance_rms_m=0.14))
    assert text.startswith("target-distance RMS") and used == pytest.approx(0.14 / 0.15)
    text, used = robustness.closest_criterion(_cell(min_separation_m=1.05))
    assert text.startswith("min separation") and used == pytest.approx(1.0 / 1.05)


def test_spacing_counts_where_it_is_tighter_than_the_settle_tolerance():
    c = _cell(criteria={**CRITERIA, "spacing_tol_deg": 5}, spacing_error_max_deg=6.0)
    text, used = robustness.closest_criterion(c)
    assert text.startswith("spacing error") and used == pytest.approx(1.2)


def test_optional_criteria_and_missing_metrics():
    crit = {**CRITERIA, "circling_rate_tol_frac": 0.1, "max_settle_time_s": 2.0}
    text, used = robustness.closest_criterion(_cell(criteria=crit, circling_rate_rad_s=0.2))
    assert text.startswith("circling rate") and used == pytest.approx(0.1 / 0.03)
    assert robustness.closest_criterion(_cell(target_distance_rms_m=None)) is None
    assert robustness.closest_criterion(_cell(criteria=None)) is None


def test_table_lists_failures_and_near_cells():
    cells = [
        _cell(),
        _cell(scenario="moving-target", passed=False, failures=["heading error 15.1 deg > 15 deg"]),
        _cell(scenario="four-drones", min_separation_m=1.1),
    ]
    out = robustness.table(cells, ["static-target", "moving-target", "four-drones"], ["nominal"])
    assert "| nominal | pass 0.030 / 2.80 / 1.8 / 0.290 | **FAIL** " in out
    assert "- moving-target × nominal: heading error 15.1 deg > 15 deg" in out
    assert "- four-drones × nominal: min separation 1.10 m vs safety distance 1 (91 %)" in out
    assert "static-target × nominal: heading" not in out  # 53 %: not near
