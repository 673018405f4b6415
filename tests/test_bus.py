"""Zenoh bus wrapper against real Zenoh sessions (peer mode, loopback TCP, multicast off)."""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest
import zenoh

from flightd.io import rtsched
from flightd.io.bus import Bus, SampleQueue, zenoh_config
from tests.helpers import async_wait_until, free_tcp_port, wait_until, zenoh_peer_config

REPO = Path(__file__).resolve().parent.parent


def test_zenoh_config_sets_everything_explicitly(tmp_path):
    c = zenoh_config(listen=["tcp/127.0.0.1:7000"], connect=["tcp/127.0.0.1:7001"])
    assert c.get_json("mode") == '"peer"'
    assert c.get_json("listen/endpoints") == '["tcp/127.0.0.1:7000"]'
    assert c.get_json("connect/endpoints") == '["tcp/127.0.0.1:7001"]'
    assert c.get_json("scouting/multicast/enabled") == "false"
    assert c.get_json("transport/shared_memory/enabled") == "false"
    # default listen: none at all (not Zenoh's all-interfaces default)
    assert zenoh_config().get_json("listen/endpoints") == "[]"
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "client", transport: { link: { tx: { lease: 3000 } } } }')
    c = zenoh_config(mode="router", config_file=str(f), extra_json5={"transport/link/tx/lease": "1500"})
    assert c.get_json("mode") == '"router"'
    assert c.get_json("transport/link/tx/lease") == "1500"
    with pytest.raises(ValueError, match="mode"):
        zenoh_config(mode="server")


def test_zenoh_config_keeps_a_files_mode_and_endpoints_when_not_given(tmp_path):
    f = tmp_path / "client.json5"
    f.write_text(
        '{ mode: "client", connect: { endpoints: ["tls/127.0.0.1:7447"] },'
        ' listen: { endpoints: ["tcp/127.0.0.1:7448"] } }'
    )
    c = zenoh_config(None, (), (), False, str(f))
    assert c.get_json("mode") == '"client"'
    assert c.get_json("connect/endpoints") == '["tls/127.0.0.1:7447"]'
    assert c.get_json("listen/endpoints") == '["tcp/127.0.0.1:7448"]'
    # given ones replace the file's
    c = zenoh_config("peer", ["tcp/127.0.0.1:7000"], ["tcp/127.0.0.1:7001"], False, str(f))
    assert c.get_json("mode") == '"peer"'
    assert c.get_json("listen/endpoints") == '["tcp/127.0.0.1:7000"]'
    assert c.get_json("connect/endpoints") == '["tcp/127.0.0.1:7001"]'
    # a file that sets no listen endpoints listens nowhere, never on Zenoh's all-interfaces default
    g = tmp_path / "bare.json5"
    g.write_text('{ mode: "peer" }')
    assert zenoh_config(None, (), (), False, str(g)).get_json("listen/endpoints") == "[]"
    assert zenoh_config(None).get_json("mode") == '"peer"'


def _connected(a: Bus, b: Bus, key: str) -> None:
    """Wait until a publisher on ``a`` reaches a subscriber on ``b`` (route establishment)."""
    got = threading.Event()
    sub = b.session.declare_subscriber(key, lambda s: got.set())
    pub = a.publisher(key)
    wait_until(lambda: pub.put(b"ping") and got.wait(0.05), 10.0, message=f"route {key}")
    sub.undeclare()


def test_pub_sub_delivers_to_the_loop_thread(zenoh_buses):
    a, b = zenoh_buses(2)
    _connected(a, b, "t/warm")

    async def main():
        loop_thread = threading.get_ident()
        got: list[tuple[str, bytes, float, int]] = []
        sub = b.subscribe_latest("t/x", lambda k, p, t: got.append((k, p, t, threading.get_ident())))
        pub = a.publisher("t/x")
        await async_wait_until(lambda: pub.put(b"hello") and got, 10.0, 0.02, "first sample")
        got.clear()
        t0 = time.monotonic()
        # one message per loop turn so nothing is coalesced; check the stream arrives in order
        for i in range(50):
            want = str(i).encode()
            pub.put(want)
            await async_wait_until(lambda w=want: got and got[-1][1] == w, 5.0, 0.001)
        numbers = [int(p) for _, p, _, _ in got if p.isdigit()]  # warm-up stragglers may precede
        assert numbers == list(range(50))
        assert all(k == "t/x" for k, _, _, _ in got)
        assert all(tid == loop_thread for *_, tid in got)
        now = time.monotonic()
        # receive stamps are monotonic-clock; a warm-up straggler was received before t0
        assert all(t0 <= t <= now for _, p, t, _ in got if p.isdigit())
        assert sub.received >= 50

    asyncio.run(main())


def test_direct_subscription_runs_on_zenohs_receiving_thread_in_order(zenoh_buses):
    a, b = zenoh_buses(2)
    _connected(a, b, "d/warm")
    python_threads = {t.native_id for t in threading.enumerate()}
    got: list[tuple[bytes, int, str]] = []
    b.subscribe_direct(
        "d/x", lambda s: got.append((s.payload.to_bytes(), threading.get_native_id(), str(s.key_expr)))
    )
    pub = a.publisher("d/x")
    wait_until(lambda: pub.put(b"w") and got, 10.0, message="first direct sample")
    got.clear()
    # one sample in flight at a time: the publishers drop under congestion (the daemon's QoS),
    # and what is tested here is the delivery thread and the order, not Zenoh's transport
    for i in range(50):
        want = str(i).encode()
        pub.put(want)
        wait_until(lambda w=want: any(p == w for p, _, _ in got), 10.0, message=f"sample {i}")
    assert [int(p) for p, _, _ in got if p.isdigit()] == list(range(50))
    assert {k for _, _, k in got} == {"d/x"}
    # no Python thread of the binding in between: a thread that Zenoh started (not one that
    # existed before, and not one of the binding's callback threads, which are Python threads)
    tids = {tid for _, tid, _ in got}
    assert not tids & python_threads
    assert not tids & {t.native_id for t in threading.enumerate() if "pyo3" in t.name}


def _thread_names() -> set[str]:
    # rtsched's reader skips a thread that exits between the listing and the read
    return set(rtsched.thread_names().values())


def test_a_large_payload_to_a_local_peer_maps_no_shared_memory(zenoh_buses):
    # With Zenoh's shared memory on, the first payload over its threshold to a peer on this
    # host goes through a pool that the sender creates and the receiver maps whole, and
    # "Watchdog ..." threads start: a daemon's memory jumped by the pool's size.
    a, b = zenoh_buses(2)
    _connected(a, b, "m/warm")
    got: list[int] = []
    b.subscribe_direct("m/big", lambda s: got.append(len(s.payload.to_bytes())))
    pub = a.publisher("m/big")
    before = _thread_names()
    big = b"x" * 64 * 1024
    wait_until(lambda: pub.put(big) and got, 10.0, message="a 64 KiB sample")
    for _ in range(5):  # a few more, one at a time
        n = len(got)
        pub.put(big)
        wait_until(lambda n=n: len(got) > n, 10.0, message="the next 64 KiB sample")
    assert set(got) == {len(big)}
    watchdogs = {n for n in _thread_names() - before if n.startswith("Watchdog")}
    assert not watchdogs, f"Zenoh started its shared-memory threads: {sorted(watchdogs)}"


def test_queued_subscriptions_keep_every_sample_in_order_until_drained(zenoh_buses):
    a, b = zenoh_buses(2)
    _connected(a, b, "q/warm")
    got: list[tuple[str, bytes, float, int]] = []
    q = SampleQueue(lambda k, p, t: got.append((k, p, t, threading.get_ident())), maxlen=100)
    b.subscribe_queued("q/a", q)
    b.subscribe_queued("q/b", q)  # two keys into one queue, in arrival order
    pa, pb = a.publisher("q/a"), a.publisher("q/b")
    wait_until(lambda: pa.put(b"w") and q.received, 10.0, message="first queued sample")
    q.drain()
    got.clear()
    base = q.received
    t0 = time.monotonic()
    # one sample in flight at a time: the publishers drop under congestion (the daemon's QoS),
    # and what is tested here is the queue, not Zenoh's transport. A warm-up sample still in
    # flight may count as received here; it comes before sample 0 (one publisher keeps order),
    # so the drains below go on until every numbered sample is in.
    for i in range(40):
        (pa if i % 2 == 0 else pb).put(str(i).encode())
        wait_until(lambda n=base + i + 1: q.received >= n, 10.0, message=f"queued sample {i}")
    assert got == []  # nothing runs until the reader drains

    def numbered():
        return [(k, int(p)) for k, p, _, _ in got if p.isdigit()]

    wait_until(lambda: q.drain() >= 0 and len(numbered()) >= 40, 10.0, message="all 40 drained")
    numbers = numbered()
    assert numbers == [("q/a" if i % 2 == 0 else "q/b", i) for i in range(40)]
    assert {tid for *_, tid in got} == {threading.get_ident()}  # on the draining thread
    assert all(t0 <= t <= time.monotonic() for _, _, t, _ in got)  # stamped at arrival
    assert q.drain() == 0 and q.overwritten == 0
    # a reader that falls behind loses the oldest, counted
    got.clear()
    base = q.received
    for i in range(150):
        pa.put(str(1000 + i).encode())
        wait_until(lambda n=base + i + 1: q.received >= n, 10.0, message=f"sample {1000 + i}")
    assert q.drain() == 100 and q.overwritten == 50
    assert [int(p) for _, p, _, _ in got] == list(range(1050, 1150))


def test_latest_value_coalescing_when_loop_is_busy(zenoh_buses):
    a, b = zenoh_buses(2)
    _connected(a, b, "t/warm")

    async def main():
        calls: list[tuple[str, bytes]] = []
        sub = b.subscribe_latest("t/*", lambda k, p, t: calls.append((k, p)))
        pa, pb = a.publisher("t/a"), a.publisher("t/b")
        await async_wait_until(lambda: pa.put(b"w") and calls, 10.0, 0.02, "warm-up sample")
        await asyncio.sleep(0)
        calls.clear()
        base = sub.received
        # Block the loop (synchronously) while 40 samples of t/a and one of t/b arrive: the loop
        # must then get only the newest t/a and the t/b, nothing stale. One sample in flight at
        # a time, so that the publishers' congestion control (DROP) never drops one.
        for i in range(40):
            pa.put(f"a{i}".encode())
            wait_until(lambda n=base + i + 1: sub.received >= n, 10.0, message=f"sample a{i}")
        pb.put(b"b0")
        wait_until(lambda: sub.received >= base + 41, 10.0, message="41 samples on the zenoh thread")
        assert calls == []
        await async_wait_until(lambda: len(calls) >= 2, 5.0)
        # every sample was in before the loop ran again: a few more turns deliver nothing more
        for _ in range(5):
            await asyncio.sleep(0)
        assert sorted(calls) == [("t/a", b"a39"), ("t/b", b"b0")]
        assert sub.overwritten >= 39

    asyncio.run(main())


def test_poll_mode_without_loop(zenoh_buses):
    a, b = zenoh_buses(2)
    sub = b.subscribe_latest("p/**")
    # same priority lane for both, so delivery is FIFO across the two keys
    pub1, pub2 = a.publisher("p/one"), a.publisher("p/two")
    wait_until(lambda: pub1.put(b"1") and sub.latest("p/one"), 10.0, 0.02)
    pub2.put(b"2")
    wait_until(lambda: sub.latest("p/two"), 5.0)
    assert sub.latest("p/one")[1] == b"1"
    k, payload, _t = sub.latest()
    assert (k, payload) == ("p/two", b"2")
    assert sub.take("p/two")[1] == b"2"
    assert sub.take("p/two") is None
    assert sub.take()[0] == "p/one"
    assert sub.take() is None


def test_callback_needs_a_loop(zenoh_buses):
    (a,) = zenoh_buses(1)
    with pytest.raises(RuntimeError, match="loop"):
        a.subscribe_latest("x", lambda k, p, t: None)


def test_callback_exception_does_not_stop_delivery(zenoh_buses):
    a, b = zenoh_buses(2)

    async def main():
        got: list[bytes] = []

        def cb(k, p, t):
            got.append(p)
            if p == b"boom":
                raise RuntimeError("callback bug")

        b.subscribe_latest("e/x", cb)
        pub = a.publisher("e/x")
        await async_wait_until(lambda: pub.put(b"boom") and b"boom" in got, 10.0, 0.02)
        await async_wait_until(lambda: pub.put(b"after") and b"after" in got, 5.0, 0.02)

    asyncio.run(main())


def test_publisher_qos_on_the_wire(zenoh_buses):
    a, b = zenoh_buses(2)
    samples: list[zenoh.Sample] = []
    b.session.declare_subscriber("q/**", samples.append)
    rt, slow = a.publisher("q/rt"), a.publisher("q/slow", realtime=False)
    wait_until(lambda: rt.put(b"x") and any(str(s.key_expr) == "q/rt" for s in samples), 10.0, 0.02)
    wait_until(lambda: slow.put(b"y") and any(str(s.key_expr) == "q/slow" for s in samples), 10.0, 0.02)
    s_rt = next(s for s in samples if str(s.key_expr) == "q/rt")
    s_slow = next(s for s in samples if str(s.key_expr) == "q/slow")
    assert s_rt.priority == zenoh.Priority.REAL_TIME and s_rt.express
    assert s_rt.congestion_control == zenoh.CongestionControl.DROP
    assert s_slow.priority == zenoh.Priority.INTERACTIVE_HIGH and not s_slow.express
    assert s_slow.congestion_control == zenoh.CongestionControl.DROP


def test_put_after_close_returns_false_not_raise(zenoh_buses):
    (a,) = zenoh_buses(1)
    pub = a.publisher("c/x")
    assert pub.put(b"1")
    a.close()
    assert pub.put(b"2") is False and pub.errors == 1
    assert pub.put(b"3") is False and pub.errors == 2
    a.close()  # idempotent


def test_liveliness_history_undeclare_and_session_close(zenoh_buses):
    a, b, c = zenoh_buses(3)
    tok = a.declare_liveliness("flightd/1/alive")

    async def main():
        events: list[tuple[str, bool]] = []
        c.declare_liveliness("flightd/3/alive")
        b.subscribe_liveliness("flightd/*/alive", lambda k, alive: events.append((k, alive)))
        await async_wait_until(
            lambda: {("flightd/1/alive", True), ("flightd/3/alive", True)} <= set(events),
            10.0,
            message="history of existing tokens",
        )
        tok.undeclare()
        await async_wait_until(lambda: ("flightd/1/alive", False) in events, 10.0)
        c.close()
        await async_wait_until(lambda: ("flightd/3/alive", False) in events, 10.0)

    asyncio.run(main())


PEER_SCRIPT = textwrap.dedent(
    """
    import sys, time
    from flightd.io.bus import Bus
    from tests.helpers import zenoh_peer_config
    bus = Bus.open(zenoh_peer_config(None, connect_ports=[int(sys.argv[1])]))
    bus.declare_liveliness("flightd/7/alive")
    print("ready", flush=True)
    time.sleep(120)
    """
)


def test_liveliness_reports_a_killed_process(tmp_path):
    port = free_tcp_port()
    bus = Bus.open(zenoh_peer_config(port))
    events: list[tuple[str, bool]] = []
    lock = threading.Lock()

    def on_change(k, alive):
        with lock:
            events.append((k, alive))

    proc = None
    try:
        bus.subscribe_liveliness("flightd/*/alive", on_change)  # no loop: zenoh thread
        proc = subprocess.Popen(
            [sys.executable, "-c", PEER_SCRIPT, str(port)],
            cwd=REPO,
            stdout=subprocess.PIPE,
            text=True,
            env={**os.environ, "PYTHONPATH": str(REPO)},
        )
        wait_until(lambda: ("flightd/7/alive", True) in events, 30.0, message="peer token")
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        wait_until(lambda: ("flightd/7/alive", False) in events, 15.0, message="token gone after SIGKILL")
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait(10)
        if proc is not None and proc.stdout:
            proc.stdout.close()
        bus.close()


def test_wait_until_helpers():
    assert wait_until(lambda: 42, 1.0) == 42
    t0 = time.monotonic()
    with pytest.raises(AssertionError, match=r"after 0.05 s waiting for the thing \(last value 0\)"):
        wait_until(lambda: 0, 0.05, message="the thing")
    assert time.monotonic() - t0 >= 0.05

    async def main():
        n = {"calls": 0}

        async def pred():
            n["calls"] += 1
            return n["calls"] >= 3 and "done"

        assert await async_wait_until(pred, 2.0, 0.001) == "done"
        with pytest.raises(AssertionError, match="never"):
            await async_wait_until(lambda: None, 0.02, message="never")

    asyncio.run(main())
