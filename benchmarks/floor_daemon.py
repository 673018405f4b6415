"""The floor under a daemon's CPU: the required libraries at a daemon's message rates, no flightd work.

Threads: the main thread runs asyncio (MAVSDK's connection, the 25 Hz state put); ``flightd-control``
is the own-mocap loop below; Zenoh's and libmavsdk's threads are theirs.

``bench_daemon.py --floor`` starts one of these per vehicle in place of ``flightd run``, with the
same vehicle file, so that the difference between the two runs is what flightd itself costs.
It sets up what ``flightd run`` sets up for its I/O, with flightd's own I/O classes, and only that:

- the process at SCHED_FIFO ``control.realtime_priority - 10``, the own-mocap thread at the
  control priority and Zenoh's threads one above, the GIL switch interval of the daemon;
- the Zenoh session of the daemon's config (its endpoints, the peer lease, no shared memory),
  own and target mocap on Zenoh's receiving thread (:class:`~flightd.vehicle.inputs.LatestSlot`),
  the peers' and our own state key queued (:class:`~flightd.io.bus.SampleQueue`, taken and
  thrown away at 25 Hz), the liveliness token and its subscription;
- the MAVSDK connection of :class:`~flightd.io.autopilot.AutopilotLink` (the same telemetry
  subscriptions and stream rates);
- per own-mocap sample: one wake-up of the control thread, the two samples' payloads read, one
  attitude setpoint sent (level, thrust 0: the vehicles stay on the ground) and, at
  ``mocap.forward_rate_hz``, one vision pose (a fixed pose);
- at 25 Hz: one state payload of a tracking daemon's size put on the vehicle's state key.

Nothing is decoded, judged, planned or logged. The process prints ``floor ready`` on stderr once
it is connected and subscribed, and ends on SIGTERM or SIGINT, with the latency from each own
sample's arrival to its setpoint's send (p50, p99, the first tenth of the run left out) in the
daemon's exit line (``vehicle N timing: {...}``)::

    python benchmarks/floor_daemon.py VEHICLE.yaml
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import signal
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from flightd.config import load_vehicle_config  # noqa: E402
from flightd.errors import ConfigError  # noqa: E402
from flightd.io import rtsched, wire  # noqa: E402
from flightd.io.autopilot import AutopilotLink  # noqa: E402
from flightd.io.bus import Bus, SampleQueue, zenoh_config  # noqa: E402
from flightd.vehicle.control_loop import FORWARD_EARLY_S  # noqa: E402
from flightd.vehicle.daemon import (  # noqa: E402
    GIL_SWITCH_INTERVAL_S,
    PEER_LEASE_MS,
    ThreadHousekeeping,
    base_priority,
)
from flightd.vehicle.gate import raise_to_priority  # noqa: E402
from flightd.vehicle.inputs import LatestSlot  # noqa: E402

log = logging.getLogger("floor")

#: Hz, the daemon's state rate (state.publish_rate_hz's default)
STATE_HZ = 25.0


def state_payload(vid: int, peers: tuple[int, ...]) -> bytes:
    """A tracking daemon's state, encoded as the daemon encodes it (its size is what matters)."""
    return wire.encode_state(
        wire.VehicleState(
            vehicle_id=vid,
            stamp_s=time.time(),
            mission_state="track",
            position_m=(1.234567, -0.765432, 1.500012),
            velocity_m_s=(0.312345, 0.201234, -0.001234),
            q=(0.923879, 0.001234, -0.002345, 0.382683),
            reference_m=(1.244567, -0.775432, 1.5),
            yaw_ref_rad=0.785398,
            flight_mode="OFFBOARD",
            armed=True,
            in_air=True,
            healthy=True,
            formation_slot=vid - 1,
            peers_active=peers,
            step_m=(0.012, -0.02),
        )
    )


def control_thread(
    cfg, link: AutopilotLink, own: LatestSlot, target: LatestSlot, stop: threading.Event, latencies_s: list
):
    """One wake-up per own sample, its payload and the target's read, one setpoint sent, the
    pose forwarded at the configured rate (the control thread's I/O and nothing else).
    ``latencies_s`` gets, per setpoint sent, the s from the own sample's arrival (stamped on
    Zenoh's thread) to MAVSDK's call returning: the daemon's latency, measured the same way."""
    raise_to_priority(cfg.control.realtime_priority, cfg.vehicle_id, "control")
    forward_every_s = 1.0 / cfg.mocap_forward_rate_hz - FORWARD_EARLY_S if cfg.mocap_forward else math.inf
    last_forward_s = -math.inf
    last_s = time.monotonic()
    while not stop.is_set():
        now = time.monotonic()
        if not own.wait_arrival(last_s + 1e-4, now + 0.05):
            continue
        item = own.take()
        if item is None:
            continue
        sample, last_s = item
        sample.payload.to_bytes()
        tgt = target.take()
        if tgt is not None:
            tgt[0].payload.to_bytes()
        try:
            link.send_attitude(0.0, 0.0, 0.0, 0.0)
            latencies_s.append(time.monotonic() - last_s)
        except Exception as exc:  # the floor must keep running like the daemon does
            log.warning("setpoint not sent: %s", exc)
        if last_s - last_forward_s >= forward_every_s:
            last_forward_s = last_s
            try:
                link.forward_mocap(time.time(), (0.0, 0.0, 0.1), (1.0, 0.0, 0.0, 0.0))
            except Exception as exc:
                log.warning("pose not forwarded: %s", exc)


async def run(cfg) -> int:
    loop = asyncio.get_running_loop()
    stop_async = asyncio.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop_async.set)
    link = AutopilotLink(cfg.mavlink_url, cfg.vehicle_id, cfg.autopilot, cfg.ardupilot.guided_mode)
    connecting = asyncio.create_task(link.connect(cfg.connect_timeout_s))
    zcfg = zenoh_config(
        cfg.zenoh.mode,
        cfg.zenoh.listen,
        cfg.zenoh.connect,
        cfg.zenoh.multicast,
        cfg.zenoh.config_file,
        extra_json5={"transport/link/tx/lease": str(PEER_LEASE_MS)},
    )
    bus = await loop.run_in_executor(None, Bus.open, zcfg)
    own, target = LatestSlot(), LatestSlot(intervals=False)
    bus.declare_liveliness(wire.alive_key(cfg.vehicle_id))
    bus.subscribe_direct(cfg.mocap_self_key, own.on_sample)
    bus.subscribe_direct(cfg.mocap_target_key, target.on_sample)
    peers = SampleQueue(lambda key, payload, t: None)
    for p in cfg.peers:
        bus.subscribe_queued(wire.state_key(p), peers)
    bus.subscribe_queued(wire.state_key(cfg.vehicle_id), peers)
    bus.subscribe_liveliness(wire.alive_key_expr(), lambda key, alive: None, history=True)
    if not await connecting:
        print(f"floor: no autopilot on {cfg.mavlink_url}", file=sys.stderr, flush=True)
        bus.close()
        return 1
    stop = threading.Event()
    latencies_s: list[float] = []
    ctl = threading.Thread(
        target=control_thread,
        args=(cfg, link, own, target, stop, latencies_s),
        name="flightd-control",
        daemon=True,
    )
    ctl.start()
    prio = cfg.control.realtime_priority
    boosted: set[int] = set()
    pub = bus.publisher(wire.state_key(cfg.vehicle_id), realtime=True)
    payload = state_payload(cfg.vehicle_id, tuple(sorted(cfg.peers)))
    print(f"floor ready: vehicle {cfg.vehicle_id}, state {len(payload)} bytes", file=sys.stderr, flush=True)
    period_s = 1.0 / STATE_HZ
    next_s = time.monotonic()

    def boost() -> None:
        nonlocal prio
        if prio <= 0:
            return
        try:
            rtsched.boost_zenoh_threads(min(99, prio + 1), boosted)
        except rtsched.RealtimeError as exc:
            log.warning("Zenoh threads stay at normal priority: %s", exc)
            prio = 0

    # the daemon's own once-a-second housekeeping: Zenoh's new threads boosted, threads named
    housekeeping = ThreadHousekeeping(boost)
    last_look_s = -math.inf
    while not stop_async.is_set():
        next_s += period_s
        await asyncio.sleep(max(0.0, next_s - time.monotonic()))
        peers.drain()
        pub.put(payload)
        now = time.monotonic()
        if now - last_look_s >= 1.0:
            last_look_s = now
            housekeeping()
    stop.set()
    ctl.join(timeout=2.0)
    bus.close()
    await link.close()
    # the daemon's exit line, with the figures the floor has (bench_daemon.py reads it)
    lat_ms = np.array(latencies_s[len(latencies_s) // 10 :]) * 1e3  # the start-up's first tenth left out
    timing = {"ticks": int(lat_ms.size)}
    if lat_ms.size:
        timing["latency_p50_ms"] = round(float(np.percentile(lat_ms, 50)), 3)
        timing["latency_p99_ms"] = round(float(np.percentile(lat_ms, 99)), 3)
    print(f"vehicle {cfg.vehicle_id} timing: {json.dumps(timing)}", file=sys.stderr, flush=True)
    return 0


def main(argv=None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if args in (["-h"], ["--help"]):
        print("usage: floor_daemon.py VEHICLE.yaml  (started by bench_daemon.py --floor)")
        return 0
    if len(args) != 1:
        print("usage: floor_daemon.py VEHICLE.yaml", file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        cfg = load_vehicle_config(args[0])
    except ConfigError as exc:  # the same listing as flightd run's, not a traceback
        print(f"floor_daemon.py: invalid configuration:\n{exc}", file=sys.stderr)
        return 2
    prio = cfg.control.realtime_priority
    if prio > 0:
        try:
            rtsched.fifo_process(base_priority(prio))
        except rtsched.RealtimeError as exc:
            log.warning("%s: running at normal priority", exc)
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
    return asyncio.run(run(cfg))


if __name__ == "__main__":
    raise SystemExit(main())
