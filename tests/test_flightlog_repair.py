"""A flight log cut by SIGKILL: the mcap library's stream reader reads it, its indexed reader
does not, and ``flightd log repair`` makes a finished file that both read, message for message."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import pytest
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader

from flightd.io.flightlog import read_messages
from tests.helpers import wait_until
from tests.test_flightlog import WRITER_SCRIPT

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def stream_messages(path) -> list[tuple[str, int]]:
    """(topic, log_time_ns) of every message the mcap stream reader yields before the cut."""
    out, topics = [], {}
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f, skip_magic=False).records:
                if type(rec).__name__ == "Channel":
                    topics[rec.id] = rec.topic
                elif type(rec).__name__ == "Message":
                    out.append((topics[rec.channel_id], rec.log_time))
        except Exception:  # the cut: no footer, a partial record
            pass
    return out


@pytest.fixture
def cut_file(tmp_path):
    path = tmp_path / "crash.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-c", WRITER_SCRIPT, str(path)], cwd=REPO, env={**os.environ, "PYTHONPATH": REPO}
    )
    try:
        wait_until(
            lambda: path.exists() and sum(1 for t, _, _ in read_messages(path) if t == "/timing") >= 100,
            60.0,
            0.1,
            "100 /timing messages on disk",
        )
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    return path


def test_a_cut_log_reads_with_the_stream_reader_and_repairs(cut_file, tmp_path):
    ours = [(t, ns) for t, ns, _ in read_messages(cut_file)]
    assert stream_messages(cut_file) == ours and len(ours) >= 100
    with open(cut_file, "rb") as f, pytest.raises(Exception):  # noqa: B017 - whatever it raises
        list(make_reader(f).iter_messages())
    out = tmp_path / "fixed.mcap"
    r = subprocess.run(
        [sys.executable, "-m", "flightd.cli", "log", "repair", str(cut_file), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO,
    )
    assert r.returncode == 0, r.stderr
    assert f"{len(ours)} messages" in r.stdout
    with open(out, "rb") as f:
        reader = make_reader(f)
        got = [(ch.topic, m.log_time) for _, ch, m in reader.iter_messages(log_time_order=False)]
        assert reader.get_summary() is not None
    assert got == ours
    # never overwrites
    r = subprocess.run(
        [sys.executable, "-m", "flightd.cli", "log", "repair", str(cut_file), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO,
    )
    assert r.returncode == 2 and "never overwritten" in r.stderr
