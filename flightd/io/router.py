"""``flightd router``: a Zenoh router (a router-mode session of eclipse-zenoh) for the fleet network.

Threads: the main thread opens the session, prints one ``READY`` line and sleeps until SIGTERM or
SIGINT; Zenoh's own threads do the routing, TLS and access control.

The router is where the secure fleet network's rules are enforced (configs/zenoh/router-secure.json5:
mutual TLS, access control by certificate common name). It is the same routing engine as the
``zenohd`` binary, started from Python so that no second install is needed; any zenohd of the same
Zenoh version can load the same file instead.
"""

from __future__ import annotations

import logging
import signal
import sys
import threading
from collections.abc import Sequence

log = logging.getLogger(__name__)


def run_router(config_file: str | None, listen: Sequence[str] = ()) -> int:
    """Run a Zenoh router until SIGTERM / SIGINT; returns the exit status (0, or 1 if it cannot open).

    ``config_file``: Zenoh JSON5 file (its mode is replaced by ``router``). ``listen``: endpoints
    replacing the file's listen endpoints (none given: the file's; no file either: loopback
    ``tcp/127.0.0.1:7447``, never Zenoh's all-interfaces default).
    """
    from flightd.io.bus import Bus, zenoh_config

    if not listen and not config_file:
        listen = ("tcp/127.0.0.1:7447",)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    try:
        cfg = zenoh_config("router", listen, (), False, config_file)
        endpoints = cfg.get_json("listen/endpoints")
        bus = Bus.open(cfg)
    except Exception as exc:  # bad TLS files, a port in use, a config Zenoh rejects
        print(f"cannot start the Zenoh router: {exc}", file=sys.stderr)
        return 1
    try:
        print(f"READY zenoh router {bus.session.info.zid()} listening on {endpoints}", flush=True)
        while not stop.wait(1.0):
            pass
        return 0
    finally:
        bus.close()
