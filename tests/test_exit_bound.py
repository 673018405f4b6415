"""``flightd.io.exit_bound``: an armed process ends within its bound whatever hangs, and says
where it hung; a disarmed one runs on."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from flightd.io import exit_bound

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _child(code: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=REPO)
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, env=env)


def test_a_hung_process_is_ended_with_every_stack_printed():
    r = _child(
        "import threading\n"
        "from flightd.io import exit_bound\n"
        "def stuck_in_close():\n"
        "    threading.Event().wait()\n"
        "exit_bound.arm(0.3, 'demo')\n"
        "stuck_in_close()\n"
    )
    assert r.returncode == exit_bound.EXIT_FORCED, r
    assert "demo: stopping; forced exit if not done in 0.3 s" in r.stderr
    assert "stuck_in_close" in r.stderr  # the dump names where it hung


def test_a_disarmed_bound_lets_the_process_finish():
    r = _child(
        "import time\n"
        "from flightd.io import exit_bound\n"
        "exit_bound.arm(0.2, 'demo')\n"
        "exit_bound.disarm()\n"
        "time.sleep(0.6)\n"  # past the bound: only a cancelled bound lets this return
        "print('finished')\n"
    )
    assert r.returncode == 0 and r.stdout.strip() == "finished", r


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan")])
def test_a_bound_that_is_not_positive_is_refused(bad):
    with pytest.raises(ValueError, match="must be > 0"):
        exit_bound.arm(bad, "demo")
