"""Real-time priority for the control path (Linux). These run whether or not this machine
allows SCHED_FIFO: where it does, the priority must really be set; where it does not, the
refusal must be a RealtimeError that says what is needed."""

from __future__ import annotations

import os
import threading

import pytest

from flightd.io import rtsched
from tests.helpers import free_tcp_port


def _rt_allowed() -> bool:
    """Try on a throw-away thread (policies are per thread), so this process is left alone."""
    ok = []

    def probe():
        try:
            rtsched.set_fifo(1)
            ok.append(True)
        except rtsched.RealtimeError:
            ok.append(False)

    t = threading.Thread(target=probe)
    t.start()
    t.join()
    return ok[0]


def test_set_fifo_on_a_thread_or_a_named_refusal():
    got = {}

    def worker():
        try:
            rtsched.set_fifo(7)
            got["prio"] = rtsched.fifo_priority()
        except rtsched.RealtimeError as exc:
            got["error"] = exc.reason

    t = threading.Thread(target=worker)
    t.start()
    t.join()
    if "error" in got:
        assert "CAP_SYS_NICE" in got["error"] or "refused" in got["error"]
    else:
        assert got["prio"] == 7
    # the calling thread (pytest's main thread) was not touched
    assert rtsched.fifo_priority() == 0


@pytest.mark.parametrize("prio", [0, 100, -3])
def test_priority_out_of_range_is_refused(prio):
    with pytest.raises(ValueError, match=r"1\.\.99"):
        rtsched.set_fifo(prio)


def test_thread_names_lists_this_process():
    names = rtsched.thread_names()
    assert os.getpid() in names  # the main thread's tid is the pid
    ev = threading.Event()
    t = threading.Thread(target=ev.wait, name="probe-thread")
    t.start()
    try:
        assert t.native_id in rtsched.thread_names()
    finally:
        ev.set()
        t.join()


def _run_child(code: str) -> dict:
    """Run ``code`` in a fresh interpreter (real-time policies and Zenoh's process-wide runtime
    threads stay out of the test process) and return the JSON it prints last."""
    import json
    import subprocess
    import sys

    r = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
    )
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_boost_zenoh_threads_of_a_real_session():
    port = free_tcp_port()
    got = _run_child(
        f"""
import json, os, threading, zenoh
from flightd.io import rtsched
from tests.helpers import zenoh_peer_config
others = dict(rtsched.thread_names())  # before the session: none of Zenoh's
session = zenoh.open(zenoh_peer_config({port}))
names = rtsched.thread_names()
zenoh_names = sorted(n for n in names.values() if n.startswith(rtsched.ZENOH_THREAD_PREFIXES))
done = set()
try:
    boosted = rtsched.boost_zenoh_threads(5, done)
except rtsched.RealtimeError as exc:
    print(json.dumps({{"refused": exc.reason, "zenoh": zenoh_names}})); raise SystemExit(0)
out = {{
    "zenoh": zenoh_names,
    "boosted": sorted(boosted),
    "prios": sorted({{rtsched.fifo_priority(t) for t in done}}),
    "again": rtsched.boost_zenoh_threads(5, done),
    "others_fifo": sorted(n for t, n in others.items() if t in names and rtsched.fifo_priority(t)),
}}
session.close()
print(json.dumps(out))
"""
    )
    assert got["zenoh"], "a Zenoh session runs named runtime threads"
    if "refused" in got:
        assert not _rt_allowed()
        assert "SCHED_FIFO 5 refused" in got["refused"]
        return
    assert set(got["boosted"]) >= set(got["zenoh"])  # and any thread Zenoh started since
    assert got["prios"] == [5]
    # a second call does nothing twice: only a thread Zenoh started lazily since may be new
    assert not set(got["again"]) & set(got["boosted"]), got
    assert got["others_fifo"] == []  # the interpreter's own threads were not touched


def test_fifo_process_covers_earlier_and_later_threads():
    """A thread started before the call is moved too, and one started after inherits."""
    got = _run_child(
        r"""
import threading, json
from flightd.io import rtsched
ev = threading.Event()
early = threading.Thread(target=ev.wait); early.start()
try:
    rtsched.fifo_process(4)
except rtsched.RealtimeError as exc:
    ev.set(); early.join(); print(json.dumps({"refused": exc.reason})); raise SystemExit(0)
late = threading.Thread(target=ev.wait); late.start()
got = {n: rtsched.fifo_priority(t.native_id) for n, t in (("early", early), ("late", late))}
got["main"] = rtsched.fifo_priority()
ev.set(); early.join(); late.join()
print(json.dumps(got))
"""
    )
    if "refused" in got:
        assert not _rt_allowed()
        assert "SCHED_FIFO 4 refused" in got["refused"]
    else:
        assert got == {"early": 4, "late": 4, "main": 4}
