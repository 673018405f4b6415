"""Reusable test helpers: free loopback ports, Zenoh peer configs, polling with deadlines.

Import from tests as ``from tests.helpers import free_tcp_port, wait_until, ...`` (the repo root
is on ``sys.path`` when pytest runs from it; ``tests/`` is a package).
"""

from __future__ import annotations

import asyncio
import inspect
import socket
import subprocess
import sys
import time
from collections.abc import Awaitable, Callable, Iterable
from pathlib import Path
from typing import Any

from sim import ports

LOOPBACK = "127.0.0.1"


def _free_port(kind: int) -> int:
    # A small race remains until the test binds it, which is why callers should bind soon after
    # asking; parallel workers get disjoint ranges (conftest), so they never race each other.
    return ports.free_port(kind)


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    return _free_port(socket.SOCK_STREAM)


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago."""
    return _free_port(socket.SOCK_DGRAM)


def zenoh_endpoint(port: int) -> str:
    """``tcp/127.0.0.1:<port>``."""
    return f"tcp/{LOOPBACK}:{int(port)}"


def named_zenoh_threads(deadline_s: float = 20.0) -> dict[int, str]:
    """This process's ``{tid: name}`` once a Zenoh runtime thread is among them (a Rust thread
    names itself when it first runs, so right after ``zenoh.open()`` on a loaded machine they may
    still be unnamed), or as they are at the deadline."""
    from flightd.io import rtsched

    end = time.monotonic() + deadline_s
    while True:
        names = rtsched.thread_names()
        if any(n.startswith(rtsched.ZENOH_THREAD_PREFIXES) for n in names.values()) or time.monotonic() > end:
            return names
        time.sleep(0.01)


def zenoh_peer_config(listen_port: int | None, connect_ports: Iterable[int] = (), **extra_json5: str):
    """A peer-mode ``zenoh.Config`` for tests: multicast scouting off, loopback TCP only.

    ``listen_port`` None means: listen nowhere. ``extra_json5`` keys use ``__`` for ``/``, e.g.
    ``transport__link__tx__lease="1000"`` (ms; shortens how long a killed peer looks alive).
    """
    from flightd.io.bus import zenoh_config

    return zenoh_config(
        mode="peer",
        listen=[] if listen_port is None else [zenoh_endpoint(listen_port)],
        connect=[zenoh_endpoint(p) for p in connect_ports],
        multicast=False,
        extra_json5={k.replace("__", "/"): v for k, v in extra_json5.items()},
    )


def _describe(predicate: Callable[..., Any], message: str | None) -> str:
    if message:
        return message
    return getattr(predicate, "__name__", repr(predicate))


def wait_until(
    predicate: Callable[[], Any],
    timeout_s: float,
    interval_s: float = 0.01,
    message: str | None = None,
) -> Any:
    """Poll ``predicate()`` until it returns a truthy value (returned) or ``timeout_s`` passes.

    Raises AssertionError naming ``message`` (or the predicate) and the last value on timeout.
    """
    deadline = time.monotonic() + timeout_s
    last: Any = None
    while True:
        last = predicate()
        if last:
            return last
        if time.monotonic() >= deadline:
            raise AssertionError(
                f"timed out after {timeout_s:.3g} s waiting for {_describe(predicate, message)} "
                f"(last value {last!r})"
            )
        time.sleep(interval_s)


async def async_wait_until(
    predicate: Callable[[], Any] | Callable[[], Awaitable[Any]],
    timeout_s: float,
    interval_s: float = 0.01,
    message: str | None = None,
) -> Any:
    """Async :func:`wait_until`: ``predicate`` may be a plain function or a coroutine function.

    Sleeps with ``asyncio.sleep`` between polls so the event loop keeps running.
    """
    deadline = time.monotonic() + timeout_s
    last: Any = None
    while True:
        last = predicate()
        if inspect.isawaitable(last):
            last = await last
        if last:
            return last
        if time.monotonic() >= deadline:
            raise AssertionError(
                f"timed out after {timeout_s:.3g} s waiting for {_describe(predicate, message)} "
                f"(last value {last!r})"
            )
        await asyncio.sleep(interval_s)


def offline_vehicle_config(path, extra: dict | None = None):
    """A loaded vehicle config for tests that fly no autopilot: vehicle 1, a MAVLink URL and a
    Zenoh endpoint nobody uses, each section of ``extra`` merged over those (``{"log":
    {"flight_log": False}}``). Written to ``path`` (a ``.yaml`` file), as a user's would be."""
    import yaml

    from flightd.config import load_vehicle_config

    data: dict = {
        "vehicle": {"id": 1, "mavlink_url": "udpin://127.0.0.1:14541", "hover_thrust_norm": 0.49},
        "zenoh": {"listen": ["tcp/127.0.0.1:7451"]},
    }
    for k, v in (extra or {}).items():
        data.setdefault(k, {}).update(v)
    with open(path, "w", encoding="utf-8") as f:
        f.write(yaml.safe_dump(data))
    return load_vehicle_config(str(path))


class NullRecorder:
    """A control loop's flight recorder that keeps nothing."""

    def log(self, *a, **k) -> None:
        pass

    def record_setpoint(self, *a) -> None:
        pass


def offline_control_loop(cfg, gate, stop_event, on_death, loop_cls=None):
    """A control loop of ``cfg`` (``loop_cls``, default ControlLoop) with no autopilot link up
    and a recorder that keeps nothing, fed by two new mocap inputs (own, target) that share one
    drop counter; returns ``(loop, own, target)``. Feed it through ``own.slot`` and
    ``target.slot``."""
    import threading

    from flightd.vehicle.control_loop import ControlLoop
    from flightd.vehicle.inputs import DropCounter, MocapInput

    drops = DropCounter(1)
    own = MocapInput(cfg.mocap_self_key, drops)
    target = MocapInput(cfg.mocap_target_key, drops, intervals=False)
    loop = (loop_cls or ControlLoop)(
        cfg,
        gate=gate,
        own_mocap=own,
        target_mocap=target,
        drops=drops,
        recorder=NullRecorder(),
        link_up=threading.Event(),
        stop_event=stop_event,
        on_death=on_death,
    )
    return loop, own, target


#: the shipped systemd unit (tests/test_systemd_unit.py, benchmarks/bench_daemon.py --under-unit)
SYSTEMD_UNIT = Path(__file__).resolve().parent.parent / "systemd" / "flightd@.service"

#: The unit's [Service] settings that :func:`unit_service_properties` leaves out, and why: a
#: checkout's daemon runs with files in a test's or benchmark's directory instead of an
#: installed one with /etc and /var/lib.
UNIT_NOT_PASSED = {
    # lifecycle: the caller starts and stops the unit itself, as a plain service
    "Type": "lifecycle",
    "NotifyAccess": "lifecycle",
    "WatchdogSec": "lifecycle",
    "ExecStart": "replaced by this interpreter and the caller's config",
    "Environment": "replaced by the caller's config path",
    "Restart": "lifecycle",
    "RestartSec": "lifecycle",
    "TimeoutStartSec": "lifecycle",
    # identity and files of an installed vehicle
    "DynamicUser": "the dynamic user cannot read the checkout",
    "SupplementaryGroups": "with DynamicUser",
    "ConfigurationDirectory": "the config is in the caller's directory",
    "ConfigurationDirectoryMode": "with ConfigurationDirectory",
    "StateDirectory": "with DynamicUser",
    "LogsDirectory": "log.dir is in the caller's directory",
    "RuntimeDirectory": "with DynamicUser",
    "PrivateTmp": "a test's directory is under /tmp",
    "ProtectHome": "passed as read-only: the interpreter may live under a home directory",
}


def unit_service_properties(unit: Path = SYSTEMD_UNIT) -> list[str]:
    """The unit's ``[Service]`` lines (``Key=value``, in order) but those of
    :data:`UNIT_NOT_PASSED`: what ``systemd-run --property=`` takes to run a checkout's daemon
    under the unit's sandbox."""
    props = []
    section = None
    for line in unit.read_text().splitlines():
        line = line.strip()
        if line.startswith("["):
            section = line
        elif section == "[Service]" and line and not line.startswith("#") and "=" in line:
            if line.split("=", 1)[0] not in UNIT_NOT_PASSED:
                props.append(line)
    return props


def unit_run_argv(
    unit: str, config: str, log_path: str | Path, rw_dir: str | Path, extra: Iterable[str] = ()
) -> list[str]:
    """``systemd-run`` starting this checkout's ``flightd run --config CONFIG`` as transient unit
    ``unit`` under the shipped unit's ``[Service]`` settings (:func:`unit_service_properties`),
    its output appended to ``log_path``, ``rw_dir`` writable (the config's, the flight log's and
    MAVSDK's temporary files: the unit's PrivateTmp is not passed), then ``extra`` properties."""
    repo = SYSTEMD_UNIT.parent.parent
    props = [*unit_service_properties(), "ProtectHome=read-only", f"ReadWritePaths={rw_dir}"]
    props += [f"WorkingDirectory={repo}", f"StandardOutput=append:{log_path}"]
    props += [f"StandardError=append:{log_path}", *extra]
    argv = ["systemd-run", f"--unit={unit}", "--quiet", "--collect"]
    # the unit's Environment= for output (its config path is the argument below), the checkout
    # on PYTHONPATH, and a writable TMPDIR for MAVSDK
    argv += [f"--setenv=PYTHONPATH={repo}", "--setenv=PYTHONUNBUFFERED=1", f"--setenv=TMPDIR={rw_dir}"]
    argv += [f"--property={p}" for p in props]
    return [*argv, sys.executable, "-m", "flightd.cli", "run", "--config", str(config)]


def unit_property(unit: str, prop: str) -> str:
    """``systemctl show --property=PROP --value UNIT``: one property of a systemd unit, as text."""
    argv = ["systemctl", "show", f"--property={prop}", "--value", unit]
    r = subprocess.run(argv, capture_output=True, text=True, timeout=30)
    return r.stdout.strip()


def unit_main_pid(unit: str, argv_marker: str, timeout_s: float = 30.0) -> int:
    """The main process of systemd unit ``unit`` once its command line holds ``argv_marker`` (0
    if not within ``timeout_s``): the limits and the sandbox are set between systemd's fork and
    the exec, so a process that does not run our program yet may still show the manager's."""
    deadline = time.monotonic() + timeout_s
    while True:
        out = unit_property(unit, "MainPID")
        pid = int(out) if out.isdigit() else 0
        try:
            ours = pid > 0 and argv_marker.encode() in Path(f"/proc/{pid}/cmdline").read_bytes()
        except OSError:
            ours = False
        if ours:
            return pid
        if time.monotonic() > deadline:
            return 0
        time.sleep(0.05)
