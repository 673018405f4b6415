"""``flightd-sim [--config SIM.yaml] [--live]``: run the simulated world in real time.

Prints the MAVLink URLs and Zenoh keys to use, then a line ``READY`` once every endpoint is
bound and Zenoh is open (a parent process waits for it), then a ``STATUS ...`` line every
``status.print_period_s``. SIGINT and SIGTERM stop it cleanly (exit 0). A bad configuration
prints every problem (file: key: reason) to stderr and exits 2; a port or Zenoh endpoint that
cannot be opened exits 3. With ``--live`` (:mod:`sim.live`) it also serves the Foxglove live view
and prints ``live view: ws://HOST:PORT`` before ``READY``.

Threads: the main thread opens the world and then runs its real-time loop (:mod:`sim.realtime`)
until stopped; Zenoh's and the live view's threads only hand work to that loop.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading

from flightd.errors import ConfigError

EXIT_CONFIG = 2
EXIT_RUNTIME = 3


#: s from a stop request (SIGINT, SIGTERM) to the process's end at most: the clean shutdown
#: closes the endpoints in well under a second; past this, every thread's stack is printed and
#: the process exits (flightd.io.exit_bound)
SHUTDOWN_BOUND_S = 10.0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="flightd-sim",
        description="Software vehicle simulator (PX4 / ArduPilot over MAVLink, mocap and target on Zenoh).",
    )
    ap.add_argument("--config", help="SIM.yaml (default: one PX4 vehicle, static target, mocap on)")
    ap.add_argument("--check", action="store_true", help="only validate the config and exit")
    ap.add_argument("--log-level", default="WARNING")
    from sim import live as live_view

    live_view.add_arguments(ap)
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
    try:
        live_settings = live_view.settings_from_args(args)
    except ValueError as e:
        print(f"flightd-sim: {e}", file=sys.stderr)
        return EXIT_CONFIG
    if args.check:
        print(f"{cfg.source}: OK ({len(cfg.vehicles)} vehicles)")
        return 0

    from flightd.io import exit_bound, rtsched
    from sim.realtime import RealtimeLoop
    from sim.world import World

    if cfg.realtime_priority > 0:
        # The mocap system and the autopilots this stands for run on their own hardware: keep
        # their timing off the load of the machine the daemons under test share. Set before any
        # thread starts, so all of them (Zenoh's included) inherit it: they share one GIL, and a
        # normal-priority thread holding it would stall the physics loop (priority inversion).
        try:
            rtsched.fifo_process(cfg.realtime_priority)
        except rtsched.RealtimeError as exc:
            print(f"flightd-sim: running at normal priority: {exc}", file=sys.stderr, flush=True)
    try:
        world = World(cfg)
    except (ValueError, KeyError, TypeError) as e:
        # target / disturbance constructors validate their own sections
        print(f"flightd-sim: invalid configuration:\n{cfg.source}: {e}", file=sys.stderr)
        return EXIT_CONFIG
    # installed before the (slow) Zenoh open, so a stop request during startup is honoured too
    stop = threading.Event()

    def on_signal(signum, frame):
        if not stop.is_set():
            # a stop must end the process: a parent that died (PR_SET_PDEATHSIG) cannot follow up
            exit_bound.arm(SHUTDOWN_BOUND_S, "flightd-sim")
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)

    try:
        world.open()
    except Exception as e:
        print(f"flightd-sim: cannot open endpoints: {e}", file=sys.stderr)
        return EXIT_RUNTIME
    try:
        live = live_view.start_live(live_settings, world)
    except RuntimeError as e:
        print(f"flightd-sim: {e}", file=sys.stderr)
        world.close()
        return EXIT_RUNTIME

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
    if live is not None:
        print(f"live view: {live.url} (Foxglove WebSocket; see docs/live-view.md)", file=out)
    world.print_fn = lambda line: print(line, file=out, flush=True)
    loop = RealtimeLoop(
        world.step,
        world.dt_s,
        max_lag_s=cfg.max_lag_s,
        fds=world.fds(),
        on_io=world.poll_io,
        steps_per_wake=cfg.steps_per_wake,
        on_time=world.output_due,
    )
    world.loop_stats_fn = loop.stats
    if live is not None:
        orig_step = world.step

        def step_with_live():
            orig_step()
            live.tick()

        loop.step = step_with_live
    print(f"READY physics_hz={cfg.physics_hz:g} vehicles={len(world.vehicles)}", file=out, flush=True)
    try:
        world.anchor_wall_clock()
        loop.run(stop)
    except Exception:
        logging.getLogger("sim").exception("simulator loop failed")
        _leave_realtime()
        if live is not None:
            live.close()
        world.close()
        return EXIT_RUNTIME
    _leave_realtime()
    if live is not None:
        live.close()
    world.close()
    print(f"STOPPED {loop.stats()}", file=out, flush=True)
    return 0


def _leave_realtime() -> None:
    """Every thread of this process back to the normal policy before the shutdown: closing is
    not time-critical, and at SCHED_FIFO a library thread that spins while its session closes
    would starve the closing thread at its own priority (FIFO does not share time among
    equals)."""
    if not hasattr(os, "sched_setscheduler"):
        return
    try:
        tids = os.listdir("/proc/self/task")
    except OSError:
        return
    for tid in tids:
        try:
            if os.sched_getscheduler(int(tid)) == os.SCHED_FIFO:
                os.sched_setscheduler(int(tid), os.SCHED_OTHER, os.sched_param(0))
        except OSError:  # the thread ended meanwhile, or the call is refused: nothing to undo
            continue


class SimProcess:
    """``python -m sim.cli`` as a child process, for tests and tools that need a simulator.

    ``config`` is the SIM.yaml content (a dict), written to ``workdir/<name>.yaml``; stdout and
    stderr go to ``workdir/<name>.log``. :meth:`start` returns once the child printed ``READY``
    (raises RuntimeError with the log if it exits or times out first); :meth:`stop` sends
    SIGTERM (SIGKILL after ``timeout_s``) and returns the exit code. Only this child is signalled.
    """

    def __init__(self, config: dict, workdir, name: str = "sim", extra_args: list[str] | None = None):
        import pathlib

        self.config = config
        self.extra_args = list(extra_args or [])
        self.workdir = pathlib.Path(workdir)
        self.name = name
        self.config_path = self.workdir / f"{name}.yaml"
        self.log_path = self.workdir / f"{name}.log"
        self.proc = None

    def start(self, timeout_s: float = 60.0) -> SimProcess:
        import os
        import subprocess
        import time

        import yaml

        self.workdir.mkdir(parents=True, exist_ok=True)
        self.config_path.write_text(yaml.safe_dump(self.config, sort_keys=False))
        log = open(self.log_path, "w")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "sim.cli", "--config", str(self.config_path), *self.extra_args],
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=env,
        )
        log.close()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if any(line.startswith("READY") for line in self.output().splitlines()):
                return self
            if self.proc.poll() is not None:
                raise RuntimeError(f"simulator exited with {self.proc.returncode}:\n{self.output()}")
            time.sleep(0.05)
        self.stop()
        raise RuntimeError(f"simulator not READY after {timeout_s:.0f} s:\n{self.output()}")

    def output(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout_s: float = 10.0) -> int | None:
        import subprocess

        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout_s)
        return self.proc.returncode


if __name__ == "__main__":
    sys.exit(main())
