"""Every script in ``benchmarks/`` starts: ``--help`` prints its usage and exits 0, so an import
that a change in the project broke (a renamed helper, a moved module) fails here, not when someone
next runs the benchmark by hand. The scripts import their optional packages (pyswarms, atheris,
py-spy) only when they use them, so this needs the test extra alone.

Each script runs as its own process, as a user runs it, from the repository's root.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = sorted(p.name for p in (REPO / "benchmarks").glob("*.py") if not p.name.startswith("_"))
#: s; a script's import and argument parsing take well under one
START_DEADLINE_S = 60.0


def test_the_benchmarks_are_all_found():
    assert {"bench_daemon.py", "bench_live.py", "bench_sim.py", "floor_daemon.py"} <= set(SCRIPTS)


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_benchmark_script_starts(script, tmp_path):
    env = dict(os.environ, PYTHONPATH=str(REPO), PYTHONDONTWRITEBYTECODE="1")
    proc = subprocess.run(
        [sys.executable, str(REPO / "benchmarks" / script), "--help"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=START_DEADLINE_S,
    )
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-2000:]
    assert "usage:" in proc.stdout, out[-2000:]
    assert "Traceback" not in out, out[-2000:]
