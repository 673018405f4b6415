"""``flightd-sim [--config SIM.yaml]``: run the simulated world in real time.

Prints the MAVLink URLs and Zenoh keys to use, then a line ``READY`` once every endpoint is
bound and Zenoh is open (a parent process waits for it), then a ``STATUS ...`` line every
``status.print_period_s``. SIGINT and SIGTERM stop it cleanly (exit 0). A bad configuration
prints every problem (file: key: reason) to stderr and exits 2; a port or Zenoh endpoint that
cannot be opened exits 3.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading

from flightd.errors import ConfigError

EXIT_CONFIG = 2
EXIT_RUNTIME = 3


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="flightd-sim",
        description="Software vehicle simulator (PX4 / ArduPilot over MAVLink, mocap and target on Zenoh).",
    )
    ap.add_argument("--config", help="SIM.yaml (default: one PX4 vehicle, static target, mocap on)")
    ap.add_argument("--check", action="store_true", help="only validate the config and exit")
    ap.add_argument("--log-level", default="WARNING")
    args = ap.parse_args(argv)
    logging.basicConfig(
        level=getattr(logging, str(args.log_level).upper(), logging.WARNING),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )

    from sim.config import load_config

    try:
        cfg = load_config(args.config)
    except ConfigError as e:
        print(f"flightd-sim: invalid configuration:\n{e}", file=sys.stderr)
        return EXIT_CONFIG
    if args.check:
        print(f"{cfg.source}: OK ({len(cfg.vehicles)} vehicles)")
        return 0

    from sim.realtime import RealtimeLoop
    from sim.world import World

    try:
        world = World(cfg)
    except (ValueError, KeyError, TypeError) as e:
        # target / disturbance constructors validate their own sections
        print(f"flightd-sim: invalid configuration:\n{cfg.source}: {e}", file=sys.stderr)
        return EXIT_CONFIG
    try:
        world.open()
    except Exception as e:
        print(f"flightd-sim: cannot open endpoints: {e}", file=sys.stderr)
        return EXIT_RUNTIME

    stop = threading.Event()

    def on_signal(signum, frame):
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)

    out = sys.stdout
    for wv in world.vehicles:
        c = wv.cfg
        ep = wv.endpoint
        print(
            f"vehicle {c.index} sysid={c.sysid} {c.flavour}: MAVSDK {c.mavsdk_url} "
            f"(pymavlink: udpin:127.0.0.1:{c.mavlink_port}; or send to udpout:127.0.0.1:{ep.local_port}) "
            f"estimate={c.estimate}",
            file=out,
        )
        if world.bus is not None:
            print(
                f"  zenoh: mocap {cfg.mocap.key_for(c.body)}  cmd {cfg.status.cmd_key.format(sysid=c.sysid)}",
                file=out,
            )
    if world.bus is not None:
        print(
            f"zenoh {cfg.zenoh.mode} listen={cfg.zenoh.listen} connect={cfg.zenoh.connect}: "
            f"target {cfg.mocap.key_for('target')}  status {cfg.status.key}"
            f"{'' if cfg.mocap.enabled else ' (mocap disabled)'}",
            file=out,
        )
    world.print_fn = lambda line: print(line, file=out, flush=True)
    loop = RealtimeLoop(world.step, world.dt_s, max_lag_s=cfg.max_lag_s, fds=world.fds(), on_io=world.poll_io)
    orig_step = world.step

    def step_with_stats():
        orig_step()
        if world.steps % 50 == 0:
            world.loop_stats = loop.stats()

    loop.step = step_with_stats
    print(f"READY physics_hz={cfg.physics_hz:g} vehicles={len(world.vehicles)}", file=out, flush=True)
    try:
        loop.run(stop)
    except Exception:
        logging.getLogger("sim").exception("simulator loop failed")
        world.close()
        return EXIT_RUNTIME
    world.close()
    print(f"STOPPED {loop.stats()}", file=out, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
