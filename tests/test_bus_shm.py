"""Zenoh's shared-memory transport stays off in flightd's sessions (real Zenoh, loopback TCP).

With it on, the first payload above Zenoh's size threshold between two processes makes the
sender allocate a shared-memory pool and the receiver map it resident, with a watchdog thread
in each: that was a daemon's resident memory jumping by the pool's size
(docs/performance.md, "Memory"). Each case runs in a fresh process, because the pool and the
watchdog threads, once made, stay for the life of the process: a subscriber process receives
large payloads from a publisher process, and each reports its threads and its ``/dev/shm``
mappings.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import zenoh

from tests.helpers import free_tcp_port

REPO = Path(__file__).resolve().parent.parent

#: Larger than Zenoh's shared-memory message-size threshold, and than any flightd payload.
BIG_PAYLOAD_BYTES = 16 * 1024

CHILD = textwrap.dedent(
    """
    import json, os, sys, time
    from flightd.io.bus import zenoh_config
    import zenoh

    role, port, shm, n = sys.argv[1], int(sys.argv[2]), json.loads(sys.argv[3]), int(sys.argv[4])
    ep = f"tcp/127.0.0.1:{port}"
    kw = {} if shm == "default" else {"extra_json5": {"transport/shared_memory/enabled": "true"}}
    if role == "sub":
        cfg = zenoh_config(listen=[ep], **kw)
    else:
        cfg = zenoh_config(connect=[ep], **kw)
    session = zenoh.open(cfg)
    got = []
    deadline = time.monotonic() + 20.0
    if role == "sub":
        sub = session.declare_subscriber("shmtest/big", lambda s: got.append(len(s.payload.to_bytes())))
        print("ready", flush=True)
        while len(got) < n and time.monotonic() < deadline:
            time.sleep(0.01)
    else:
        pub = session.declare_publisher("shmtest/big")
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        for _ in range(n):
            pub.put(b"x" * int(sys.argv[5]))
            time.sleep(0.02)
        sys.stdin.readline()  # the subscriber has them all: report now, while the pool is held
    threads = []
    for t in os.listdir("/proc/self/task"):
        try:
            threads.append(open(f"/proc/self/task/{t}/comm").read().strip())
        except FileNotFoundError:  # the thread exited after the listing
            continue
    threads.sort()
    big_shm, all_shm = [], []
    for line in open("/proc/self/maps"):
        parts = line.split()
        if len(parts) >= 6 and parts[5].startswith("/dev/shm/"):
            all_shm.append(parts[5])
            lo, hi = (int(x, 16) for x in parts[0].split("-"))
            if hi - lo >= 1 << 20:
                big_shm.append(parts[5])
    report = {"received": got, "threads": threads}
    report.update(big_shm=sorted(set(big_shm)), all_shm=sorted(set(all_shm)))
    print(json.dumps(report), flush=True)
    session.close()
    sys.exit(0)
    """
)


def _exchange(shm_sub: str, shm_pub: str, n: int = 5) -> tuple[dict, dict]:
    """Subscriber and publisher processes, each with flightd's Zenoh config (``"default"``) or
    with the shared-memory transport turned back on (``"on"``); their reports."""
    port = free_tcp_port()
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    common = dict(cwd=REPO, env=env, text=True, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
    args = [str(port), json.dumps(shm_sub), str(n)]
    sub = subprocess.Popen([sys.executable, "-c", CHILD, "sub", *args], **common)
    pub = None
    sub_report: dict = {}
    pub_report: dict = {}
    try:
        assert sub.stdout.readline().strip() == "ready"
        pub_args = [str(port), json.dumps(shm_pub), str(n), str(BIG_PAYLOAD_BYTES)]
        pub = subprocess.Popen(
            [sys.executable, "-c", CHILD, "pub", *pub_args], stdin=subprocess.PIPE, **common
        )
        sub_report = json.loads(sub.communicate(timeout=60)[0].strip().splitlines()[-1])
        pub_report = json.loads(pub.communicate(input="\n", timeout=60)[0].strip().splitlines()[-1])
    finally:
        for p in (sub, pub):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
    # Zenoh leaves its segments in /dev/shm at exit; the two children only talked to each
    # other, so every segment they mapped is theirs.
    for name in {*sub_report.get("all_shm", ()), *pub_report.get("all_shm", ())}:
        Path(name).unlink(missing_ok=True)
    return sub_report, pub_report


def _watchdogs(report: dict) -> list[str]:
    return [t for t in report["threads"] if t.startswith("Watchdog")]


def test_zenoh_config_turns_shared_memory_off_over_a_file(tmp_path):
    from flightd.io.bus import zenoh_config

    assert zenoh_config().get_json("transport/shared_memory/enabled") == "false"
    f = tmp_path / "z.json5"
    f.write_text("{ transport: { shared_memory: { enabled: true } } }")
    assert zenoh_config(config_file=str(f)).get_json("transport/shared_memory/enabled") == "false"


def test_large_payloads_map_no_shared_memory_pool():
    sub, pub = _exchange("default", "default")
    assert sub["received"] == [BIG_PAYLOAD_BYTES] * 5
    for report in (sub, pub):
        assert report["big_shm"] == [] and _watchdogs(report) == [], report


def test_one_end_off_keeps_the_link_off_shared_memory():
    sub, pub = _exchange("default", "on")
    assert sub["received"] == [BIG_PAYLOAD_BYTES] * 5
    for report in (sub, pub):
        assert report["big_shm"] == [] and _watchdogs(report) == [], report


@pytest.mark.skipif(
    json.loads(zenoh.Config().get_json("transport/shared_memory/enabled")) is not True,
    reason="this Zenoh build has no shared-memory transport on by default",
)
def test_with_shared_memory_on_both_ends_the_pool_is_mapped():
    """The control: turned on at both ends, the pool is mapped (what the others check is gone)."""
    sub, pub = _exchange("on", "on")
    assert sub["received"] == [BIG_PAYLOAD_BYTES] * 5
    assert sub["big_shm"] and "Watchdog Confir" in _watchdogs(sub), sub
    assert pub["big_shm"], pub
