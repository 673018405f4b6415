"""``flightd``: the command line.

- ``flightd run --config VEHICLE.yaml``: fly one vehicle (the systemd service's command).
- ``flightd check FILE...``: validate configs without flying; exit 2 listing every problem as
  ``FILE: KEY.PATH: reason``, exit 0 when all are valid. Warnings (``FILE: KEY.PATH: warning:
  reason``, on stderr) do not fail the check.
- ``flightd ctl COMMAND (--vehicle ID | --all) --connect ENDPOINT``: send start / land / hold /
  abort to one vehicle or the whole fleet over Zenoh; prints which vehicles acted on it.
- ``flightd ctl status [--watch] --connect ENDPOINT``: the fleet table (:mod:`flightd.console`).
- ``flightd router [--config FILE.json5] [--listen ENDPOINT]``: the fleet's Zenoh router (the
  secure network's TLS and access control: configs/zenoh/router-secure.json5, docs/security.md).
- ``flightd log repair FILE.mcap [--out OUT.mcap]``: a flight log cut by a kill (no index, no
  footer) rewritten as a finished file the indexed readers open (docs/flight-log.md).
- ``flightd sim ...``: scenarios. The simulator is not part of the onboard package: the command
  is the ``sim`` entry point of the ``flightd.commands`` group (``sim.scenario.runner:main``),
  loaded only when ``flightd sim`` runs; without the ``[sim]`` extra it prints what to install.

Exit status: 0 success, 1 runtime failure (e.g. nobody received a command), 2 invalid input.

Runs on the main thread: parsing, then the command (``run`` hands the thread to
:func:`flightd.vehicle.daemon.run_daemon`, and it becomes the daemon's event loop).
"""

from __future__ import annotations

import argparse
import sys
import time

from flightd import __version__

EXIT_OK = 0
EXIT_FAIL = 1
EXIT_INVALID = 2

#: entry-point group of commands that live outside the onboard package
COMMANDS_GROUP = "flightd.commands"
SIM_EXTRA_HINT = "pip install 'flightd[sim]'"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="flightd", description="Onboard flight-control daemon for target surrounding."
    )
    p.add_argument("--version", action="version", version=f"flightd {__version__}")
    sub = p.add_subparsers(dest="cmd", metavar="COMMAND")

    run = sub.add_parser("run", help="fly one vehicle with a vehicle config")
    run.add_argument("--config", required=True, metavar="VEHICLE.yaml")

    chk = sub.add_parser("check", help="validate config files without flying (exit 2 on any problem)")
    chk.add_argument("files", nargs="+", metavar="FILE")

    ctl = sub.add_parser("ctl", help="send a command to one vehicle or all over Zenoh")
    ctl.add_argument("command", choices=["start", "land", "hold", "abort", "status"])
    ctl.add_argument("--watch", action="store_true", help="status: redraw the table until Ctrl-C")
    who = ctl.add_mutually_exclusive_group()
    who.add_argument("--vehicle", type=int, metavar="ID", help="vehicle id (MAVLink system id)")
    who.add_argument("--all", action="store_true", help="every vehicle of the fleet")
    ctl.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    ctl.add_argument("--listen", action="append", default=[], metavar="ENDPOINT")
    ctl.add_argument(
        "--mode", default=None, choices=["peer", "client"], help="default: the config file's, else peer"
    )
    ctl.add_argument(
        "--zenoh-config",
        metavar="FILE.json5",
        help="Zenoh JSON5 config file, e.g. the ground station's TLS client config "
        "(its endpoints apply unless --connect / --listen are given)",
    )
    ctl.add_argument(
        "--timeout", type=float, help="seconds to wait for a receiver (default 5; status: to listen, 1.5)"
    )
    ctl.add_argument("--sender", default="flightd-ctl")

    rtr = sub.add_parser("router", help="run the fleet's Zenoh router (TLS, access control)")
    rtr.add_argument("--config", metavar="FILE.json5", help="Zenoh JSON5 config, e.g. router-secure.json5")
    rtr.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="replaces the file's listen endpoints (repeatable; default without a file: tcp/127.0.0.1:7447)",
    )

    lg = sub.add_parser("log", help="flight-log tools (docs/flight-log.md)")
    lsub = lg.add_subparsers(dest="log_cmd", metavar="ACTION", required=True)
    rep = lsub.add_parser("repair", help="rewrite a flight log cut by a kill as a finished, indexed file")
    rep.add_argument("file", metavar="FILE.mcap")
    rep.add_argument("--out", metavar="OUT.mcap", help="default: FILE.repaired.mcap (never overwritten)")

    sim = sub.add_parser("sim", help="run a simulated scenario (see flightd sim --help)", add_help=False)
    sim.add_argument("rest", nargs=argparse.REMAINDER)
    return p


def cmd_check(files: list[str]) -> int:
    from flightd.config import check_report, format_problem, format_warning

    configs, problems, warnings = check_report(files)
    net_problems, net_warnings = _network_checks(configs)
    problems, warnings = problems + net_problems, warnings + net_warnings
    for prob in problems:
        print(format_problem(prob), file=sys.stderr)
    for warn in warnings:
        print(format_warning(warn), file=sys.stderr)
    if problems:
        print(f"{len(problems)} problem(s) in {len(files)} file(s)", file=sys.stderr)
        return EXIT_INVALID
    for cfg in configs:
        print(f"{cfg.path}: OK (vehicle {cfg.vehicle_id}, slot {cfg.formation.slot}/{cfg.formation.slots})")
    return EXIT_OK


def _network_checks(configs) -> tuple[list, list]:
    """The links' own checks for valid configs: the Zenoh config file's TLS files (problems) and
    a MAVLink URL that reaches beyond this machine (a warning). Kept out of flightd.config, which
    sits below the I/O layer; each is reported as ``(file, key path, reason)``."""
    from flightd.io.zenoh_files import mavlink_url_warning, zenoh_config_problems

    problems, warnings = [], []
    for cfg in configs:
        if cfg.zenoh.config_file:
            for key_path, why in zenoh_config_problems(cfg.zenoh.config_file):
                key = "zenoh.config_file" + (f" ({key_path})" if key_path else "")
                problems.append((cfg.path, key, why))
        warn = mavlink_url_warning(cfg.mavlink_url)
        if warn:
            warnings.append((cfg.path, "vehicle.mavlink_url", warn))
    return problems, warnings


def listen_ports(cfg) -> list[tuple[str, int]]:
    """The local ports a daemon binds, as (proto, port): the MAVSDK ``udpin``/``tcpin`` URL's
    and each Zenoh ``listen`` endpoint's (``tcp/`` or ``udp/``, port 0 excluded)."""
    import re

    out = []
    m = re.match(r"^(udpin|udp|tcpin)://.*:(\d+)$", cfg.mavlink_url)
    if m:
        out.append(("tcp" if m.group(1) == "tcpin" else "udp", int(m.group(2))))
    for e in cfg.zenoh.listen:
        m = re.match(r"^(tcp|udp)/.*:(\d+)(#.*)?$", e)
        if m and int(m.group(2)) != 0:
            out.append((m.group(1), int(m.group(2))))
    return out


def cmd_run(path: str) -> int:
    from flightd.config import format_problem, validate
    from flightd.io.portholders import PortInUse, check_free

    cfg, problems = validate(path)
    if problems:
        for prob in problems:
            print(format_problem(prob), file=sys.stderr)
        print(f"refusing to start: {len(problems)} problem(s) in {path}", file=sys.stderr)
        return EXIT_INVALID
    try:
        check_free(listen_ports(cfg))
    except PortInUse as exc:
        print(f"flightd run: refusing to start: {exc}", file=sys.stderr)
        return EXIT_FAIL
    from flightd.vehicle.daemon import run_daemon

    return run_daemon(cfg)


def cmd_ctl(args) -> int:
    from flightd.io import wire
    from flightd.io.bus import Bus, zenoh_config

    if args.command != "status" and args.vehicle is None and not args.all:
        print("give --vehicle ID or --all", file=sys.stderr)
        return EXIT_INVALID
    if args.vehicle is not None and not 1 <= args.vehicle <= 255:
        print(f"--vehicle must be 1..255 (got {args.vehicle})", file=sys.stderr)
        return EXIT_INVALID
    if not (args.connect or args.listen or args.zenoh_config):
        print("give --connect ENDPOINT (or --listen / --zenoh-config) to reach the fleet", file=sys.stderr)
        return EXIT_INVALID
    try:
        cfg = zenoh_config(args.mode, args.listen, args.connect, False, args.zenoh_config)
    except Exception as exc:
        print(f"bad Zenoh settings: {exc}", file=sys.stderr)
        return EXIT_INVALID
    if args.command == "status":
        from flightd.console import cmd_status

        return cmd_status(args, lambda: Bus.open(cfg))
    args.timeout = 5.0 if args.timeout is None else args.timeout
    key = wire.command_key(wire.ALL_VEHICLES if args.all else args.vehicle)
    # Time-based so that a later ctl invocation never reuses a seq the daemon has seen.
    seq = time.time_ns() // 1000
    payload = wire.encode_command(wire.Command(args.command, seq, time.time(), args.sender))
    try:
        bus = Bus.open(cfg)
    except Exception as exc:
        print(f"cannot open a Zenoh session: {exc}", file=sys.stderr)
        return EXIT_FAIL
    try:
        from flightd.console import Acks

        acks = Acks(bus.session, None if args.all else args.vehicle)
        pub = bus.session.declare_publisher(key)
        deadline = time.monotonic() + args.timeout
        while time.monotonic() < deadline and not pub.matching_status.matching:
            time.sleep(0.02)
        if not pub.matching_status.matching:
            print(f"no receiver on {key} within {args.timeout:g} s", file=sys.stderr)
            return EXIT_FAIL
        # Matching is seen before every route is up; repeat the same seq (the daemon drops repeats).
        acks.mark_sent()
        for _ in range(3):
            pub.put(payload)
            time.sleep(0.05)
        print(f"sent {args.command} to {key} (seq {seq})", flush=True)
        acks.report(args.command)
        pub.undeclare()
        return EXIT_OK
    finally:
        bus.close()


def cmd_log_repair(path: str, out: str | None) -> int:
    import contextlib
    import os

    from mcap.exceptions import McapError

    from flightd.io.flightlog import repair

    dst = out or (path[: -len(".mcap")] if path.endswith(".mcap") else path) + ".repaired.mcap"
    try:
        n = repair(path, dst)
    except FileExistsError:
        print(f"flightd log repair: {dst} exists (never overwritten): pass --out", file=sys.stderr)
        return EXIT_INVALID
    except (OSError, McapError) as exc:
        print(f"flightd log repair: {path}: {exc}", file=sys.stderr)
        with contextlib.suppress(OSError):
            if os.path.getsize(dst) == 0:
                os.remove(dst)
        return EXIT_INVALID
    print(f"{dst}: {n} messages")
    return EXIT_OK


def cmd_sim(argv: list[str]) -> int:
    """``flightd sim ARGS``: hand over to the simulator's mission runner, found by entry point."""
    from importlib.metadata import entry_points

    found = entry_points(group=COMMANDS_GROUP, name="sim")
    if not found:
        print(
            f"flightd sim is not installed (no 'sim' entry point in {COMMANDS_GROUP}): {SIM_EXTRA_HINT}",
            file=sys.stderr,
        )
        return EXIT_INVALID
    try:
        sim_main = next(iter(found)).load()
    except ImportError as exc:
        missing = (exc.name or "").partition(".")[0]
        if missing in ("", "flightd", "sim"):
            raise  # a defect of this project, not a missing extra: keep the traceback
        print(
            f"flightd sim needs the simulator extra ({missing} is missing): {SIM_EXTRA_HINT}", file=sys.stderr
        )
        return EXIT_INVALID
    return sim_main(argv)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] == "sim":
        return cmd_sim(argv[1:])
    parser = _parser()
    args = parser.parse_args(argv)
    if args.cmd == "run":
        return cmd_run(args.config)
    if args.cmd == "check":
        return cmd_check(args.files)
    if args.cmd == "ctl":
        return cmd_ctl(args)
    if args.cmd == "log":
        return cmd_log_repair(args.file, args.out)
    if args.cmd == "router":
        from flightd.io.router import run_router

        return run_router(args.config, args.listen)
    parser.print_help()
    return EXIT_INVALID


if __name__ == "__main__":
    sys.exit(main())
