"""MCAP flight log: finished files read by the standard reader, crash-cut files by read_messages."""

from __future__ import annotations

import errno
import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.exceptions import McapError
from mcap.reader import make_reader

from flightd.io.flightlog import TOPICS, FlightLog, encode_json, read_messages
from tests.helpers import wait_until

REPO = Path(__file__).resolve().parent.parent


def test_finished_file_has_index_schemas_and_messages(tmp_path):
    path = tmp_path / "flight.mcap"
    t0 = time.time_ns()
    with FlightLog(path, metadata={"vehicle_id": "3"}) as fl:
        for i in range(500):
            msg = {"stamp_s": i * 1e-3, "position_m": np.array([i, 0.0, 1.0]), "q": [1.0, 0.0, 0.0, 0.0]}
            assert fl.log("/mocap/self", t0 + i * 1_000_000, msg)
        assert fl.log("/events", t0 + 500_000_000, {"event": "takeoff", "detail": "ok"})
        assert fl.log("/custom/thing", t0 + 600_000_000, {"n": np.int64(7)})
    assert fl.written == 502 and fl.dropped == 0 and fl.write_error is None
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == 502
        topics = {ch.topic for ch in summary.channels.values()}
        assert set(TOPICS) <= topics and "/custom/thing" in topics
        for ch in summary.channels.values():
            assert ch.message_encoding == "json"
            schema = summary.schemas[ch.schema_id]
            assert schema.encoding == "jsonschema"
            assert json.loads(schema.data)["type"] == "object"
        msgs = [(ch.topic, m.log_time, json.loads(m.data)) for _, ch, m in reader.iter_messages()]
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert meta["flight"] == {"vehicle_id": "3"}
    assert meta["flightlog"]["written"] == "502" and meta["flightlog"]["dropped"] == "0"
    first = {"stamp_s": 0.0, "position_m": [0.0, 0.0, 1.0], "q": [1.0, 0.0, 0.0, 0.0]}
    assert msgs[0] == ("/mocap/self", t0, first)
    assert msgs[-1] == ("/custom/thing", t0 + 600_000_000, {"n": 7})
    # our sequential reader agrees with the indexed reader on a finished file
    assert list(read_messages(path)) == msgs


def test_encoding_numpy_and_non_finite():
    msg = {"a": np.array([1.0, math.nan]), "b": np.float32(2.5), "c": math.inf, "d": {"e": (1, 2)}}
    out = json.loads(encode_json(msg))
    assert out == {"a": [1.0, None], "b": 2.5, "c": None, "d": {"e": [1, 2]}}


def test_bad_messages_are_refused_not_raised(tmp_path):
    with FlightLog(tmp_path / "f.mcap") as fl:
        assert fl.log("/events", 1, {"x": object()}) is False
        assert fl.log("no-slash", 1, {}) is False
        assert fl.log("/events", -5, {}) is False
        assert fl.log("/events", math.nan, {}) is False  # type: ignore[arg-type]
        assert fl.log("/events", 2, {"ok": True})
    assert fl.encode_errors == 4 and fl.written == 1
    assert fl.log("/events", 3, {}) is False  # after close
    assert [m[2] for m in read_messages(tmp_path / "f.mcap")] == [{"ok": True}]


def test_never_overwrites_an_existing_file(tmp_path):
    p = tmp_path / "f.mcap"
    p.write_bytes(b"previous flight")
    fl = FlightLog(p)  # the writer thread creates the file: the constructor does no I/O
    wait_until(lambda: fl.write_error is not None, 10.0, 0.01, "the writer refuses the file")
    assert isinstance(fl.write_error, FileExistsError)
    assert fl.log("/events", 1, {"x": 1}) is False
    fl.close()
    assert fl.counters()["dropped_write_error"] == 1
    assert p.read_bytes() == b"previous flight"


def test_full_disk_drops_and_counts(tmp_path):
    """A disk with no space left (/dev/full answers every write with ENOSPC): no call raises or
    waits, every record is counted as dropped."""
    fl = FlightLog(tmp_path / "f.mcap", opener=lambda _p: open("/dev/full", "wb"), flush_period_s=0.05)
    wait_until(lambda: fl.write_error is not None, 10.0, 0.01, "the writer sees the full disk")
    assert isinstance(fl.write_error, OSError) and fl.write_error.errno == errno.ENOSPC
    ok = sum(fl.log("/setpoint", i, {"i": i}) for i in range(1000))
    fl.close()
    c = fl.counters()
    assert ok == 0 and c["written"] == 0
    assert c["dropped"] == c["dropped_write_error"] == 1000 and fl.dropped_by_topic == {"/setpoint": 1000}


def test_disk_that_blocks_never_blocks_the_caller(tmp_path):
    """The file is a named pipe nobody reads: the writer thread blocks opening it (as on a hung
    disk). Callers still return at once; once the queue is full every record is a counted drop.
    The calls run on a thread with a deadline: a blocking call fails the test instead of hanging."""
    fifo = tmp_path / "stuck.mcap"
    os.mkfifo(fifo)
    fl = FlightLog(fifo, queue_size=50, opener=lambda p: open(p, "wb"))
    results: list[bool] = []
    caller = threading.Thread(
        target=lambda: results.extend(fl.log("/state", i, {"i": i}) for i in range(500))
    )
    caller.start()
    caller.join(30.0)
    assert not caller.is_alive(), "log() blocked behind a stuck disk"
    assert sum(results) == 50 and fl.written == 0
    assert fl.counters()["dropped_queue_full"] == 450 == fl.dropped
    fl.close(timeout_s=0.5)  # the writer is still stuck: close gives up instead of hanging
    # unblock the writer (a reader appears) so that its thread ends with the test
    with open(fifo, "rb") as reader:
        while reader.read(65536):
            pass


def test_full_queue_drops_and_counts_without_blocking(tmp_path):
    fl = FlightLog(tmp_path / "f.mcap", queue_size=10)
    # A tight loop of 20000 calls fills a 10-slot queue faster than the writer thread drains
    # it: some must be dropped (and counted), and no call may wait for the writer.
    worst_s = 0.0
    ok = 0
    for i in range(20000):
        t = time.perf_counter()
        ok += fl.log("/timing", i, {"i": i})
        worst_s = max(worst_s, time.perf_counter() - t)
    fl.close()
    assert fl.dropped > 0 and fl.dropped_by_topic == {"/timing": fl.dropped}
    assert ok + fl.dropped == 20000 and fl.written == ok
    got = [m[2]["i"] for m in read_messages(tmp_path / "f.mcap")]
    assert len(got) == ok and got == sorted(got)
    assert worst_s < 0.5, worst_s  # no call waited for I/O (generous for a loaded machine)


def test_periodic_flush_makes_data_visible_while_open(tmp_path):
    path = tmp_path / "live.mcap"
    fl = FlightLog(path, flush_period_s=0.2)
    try:
        for i in range(50):
            fl.log("/timing", i, {"i": i})
        # nothing forces a chunk to close except the flush timer
        # (the writer thread creates the file: it may not be there yet)
        wait_until(
            lambda: path.exists() and len(list(read_messages(path))) == 50, 10.0, 0.05, "50 flushed messages"
        )
        # the writer thread counts a flush after its fsync, so the data can be readable a moment
        # before the count moves: wait for it too, never read it at once
        wait_until(lambda: fl.flushes >= 1, 10.0, 0.01, "the flush counted")
        assert fl.written == 50
    finally:
        fl.close()


def test_not_mcap_is_an_error_and_empty_is_empty(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"this is not an mcap file at all")
    with pytest.raises(McapError):
        list(read_messages(bad))
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    assert list(read_messages(empty)) == []


def test_truncated_at_every_offset_never_raises(tmp_path):
    path = tmp_path / "f.mcap"
    with FlightLog(path, chunk_size=512, flush_period_s=0.05) as fl:
        for i in range(200):
            fl.log("/timing", i, {"i": i, "pad": "x" * 20})
    data = path.read_bytes()
    full = [m[2]["i"] for m in read_messages(path)]
    assert full == list(range(200))
    cut = tmp_path / "cut.mcap"
    prev = 0
    for n in range(8, len(data), max(1, len(data) // 300)):
        cut.write_bytes(data[:n])
        got = [m[2]["i"] for m in read_messages(cut)]
        assert got == list(range(len(got)))  # always a clean prefix
        assert len(got) >= prev  # more bytes never yield fewer messages
        prev = len(got)


WRITER_SCRIPT = textwrap.dedent(
    """
    import sys, time
    from flightd.io.flightlog import FlightLog
    fl = FlightLog(sys.argv[1], flush_period_s=0.2)
    i = 0
    next_t = time.monotonic()
    while True:  # 200 Hz until killed; never closed
        fl.log("/timing", time.time_ns(), {"i": i, "loop_dt_s": 0.005})
        if i % 50 == 0:
            fl.log("/events", time.time_ns(), {"event": "tick", "detail": str(i)})
        i += 1
        next_t += 0.005
        time.sleep(max(0.0, next_t - time.monotonic()))
    """
)


def test_sigkilled_writer_leaves_a_readable_file(tmp_path):
    path = tmp_path / "crash.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-c", WRITER_SCRIPT, str(path)],
        cwd=REPO,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    try:

        def count_timing():
            if not path.exists():
                return 0
            return sum(1 for t, _, _ in read_messages(path) if t == "/timing")

        # the file is readable while being written, and grows (flushes happen)
        wait_until(lambda: count_timing() >= 200, 60.0, 0.1, "200 /timing messages on disk")
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == -signal.SIGKILL
    msgs = list(read_messages(path))
    timing = [m for t, _, m in msgs if t == "/timing"]
    events = [m for t, _, m in msgs if t == "/events"]
    assert len(timing) >= 200
    assert [m["i"] for m in timing] == list(range(len(timing)))  # no gap, no garbage
    assert events and events[0] == {"event": "tick", "detail": "0"}
    stamps = [t_ns for _, t_ns, _ in msgs]
    assert all(abs(t - time.time_ns()) < 600e9 for t in stamps)  # wall-clock ns


def test_concurrent_loggers(tmp_path):
    path = tmp_path / "f.mcap"
    fl = FlightLog(path)

    def worker(topic):
        for i in range(1000):
            fl.log(topic, i, {"i": i})

    threads = [threading.Thread(target=worker, args=(t,)) for t in ("/state", "/setpoint", "/peers")]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    fl.close()
    by_topic: dict[str, list[int]] = {}
    for topic, _, m in read_messages(path):
        by_topic.setdefault(topic, []).append(m["i"])
    assert fl.dropped == 0
    topics = ("/state", "/setpoint", "/peers")
    assert {k: sorted(v) for k, v in by_topic.items()} == {t: list(range(1000)) for t in topics}


def test_log_values_are_encoded_by_the_writer_and_counted_like_log(tmp_path):
    """Records queued as values (the control thread's setpoints) come out as the encoder made
    them, in order among the others; one the encoder refuses is an encode error, not a crash."""
    path = tmp_path / "flight.mcap"
    t0 = time.time_ns()

    def enc(values):
        if values[0] < 0:
            raise ValueError("negative")
        return encode_json({"i": values[0], "name": values[1]})

    with FlightLog(path) as fl:
        for i in range(300):
            assert fl.log_values("/setpoint", t0 + i, enc, (i, "track"))
            if i % 100 == 0:
                assert fl.log("/events", t0 + i, {"event": "mark", "i": i})
        assert fl.log_values("/setpoint", t0 + 400, enc, (-1, "x"))
        assert fl.log_values("/setpoint", -5, enc, (1, "x"))  # outside MCAP's log time
        assert fl.log_values("no-slash", t0, enc, (1, "x"))
    assert fl.written == 303 and fl.encode_errors == 3 and fl.dropped == 0
    got = list(read_messages(path))
    sp = [(t, m) for topic, t, m in got if topic == "/setpoint"]
    assert sp == [(t0 + i, {"i": i, "name": "track"}) for i in range(300)]
    assert [m["i"] for topic, _, m in got if topic == "/events"] == [0, 100, 200]
    assert not fl.log_values("/setpoint", t0, enc, (1, "x"))  # closed


def test_log_values_on_a_full_disk_are_dropped_and_counted(tmp_path):
    fl = FlightLog(tmp_path / "f.mcap", opener=lambda _p: open("/dev/full", "wb"), flush_period_s=0.05)
    wait_until(lambda: fl.write_error is not None, 10.0, 0.01, "the writer sees the full disk")
    for i in range(10):
        assert not fl.log_values("/setpoint", time.time_ns(), lambda v: b"{}", (i,))
    fl.close()
    assert fl.counters()["dropped_write_error"] == 10 and fl.dropped_by_topic["/setpoint"] == 10


def test_the_writer_wakes_in_the_slot_it_is_given(tmp_path):
    """With ``wake_slot`` the writer asks it when to wake for each batch (on its own thread) and
    wakes then; a slot that raises leaves the batch at its due time."""
    asked: list[tuple[float, str]] = []
    fail = threading.Event()

    def slot(t_s):
        asked.append((t_s, threading.current_thread().name))
        if fail.is_set():
            raise RuntimeError("no schedule")
        return t_s + 0.001

    fl = FlightLog(tmp_path / "f.mcap", batch_period_s=0.02, flush_period_s=0.1)
    fl.wake_slot = slot
    t0 = time.time_ns()
    for i in range(20):
        assert fl.log("/events", t0 + i, {"i": i})
    wait_until(lambda: fl.counters()["written"] == 20, 10.0, 0.01, "the batch is written")
    n = len(asked)
    assert n >= 1 and all(name.startswith("flightlog:") for _, name in asked)
    fail.set()
    assert fl.log("/events", t0 + 20, {"i": 20})
    wait_until(lambda: fl.counters()["written"] == 21, 10.0, 0.01, "written though the slot raised")
    fl.close()
    assert len(asked) > n
    assert [m["i"] for _, _, m in read_messages(tmp_path / "f.mcap")] == list(range(21))
