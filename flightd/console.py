"""The fleet console: ``flightd ctl status [--watch]`` and the acknowledgements ``flightd ctl``
prints after a command.

Threads: Zenoh runs :meth:`Fleet.on_sample` on its own threads (decode and store under a lock);
everything else runs on the command's main thread. Imported only by the ``ctl`` command; the
terminal table is drawn with ``rich``, imported lazily, so ``flightd run`` never loads it.

The table lists every vehicle heard on ``flightd/*/state`` (:class:`flightd.io.wire.VehicleState`):
id, mission state, autopilot mode, armed, position (ENU, m), reference error ``|p - p_d|`` (m),
target lost, peers active and avoided, drops (sum of the per-source counters), age of the last
state (s, by this machine's clock at reception) and the last error. On a terminal it is a rich
table (redrawn in place with ``--watch``); otherwise a plain table, one vehicle per line, columns
separated by spaces, the last error last (it may contain spaces), so ``grep`` and ``awk`` work.
"""

from __future__ import annotations

import math
import signal
import sys
import threading
import time
from dataclasses import dataclass

from flightd.errors import DecodeError
from flightd.io import wire

#: ``flightd ctl status`` without --watch listens this long when --timeout is not given [s]
STATUS_LISTEN_S = 1.5
#: ``--watch`` redraw period [s]
WATCH_PERIOD_S = 0.25
#: after a command, how long to watch the states for its effect [s] (less once all answered)
ACK_WAIT_S = 2.0

COLUMNS = (
    "ID", "STATE", "MODE", "ARMED", "POSITION_M", "REF_ERR_M", "TGT_LOST", "PEERS", "AVOIDED",
    "DROPS", "AGE_S", "LAST_ERROR",
)  # fmt: skip


@dataclass
class Heard:
    """The last state of one vehicle and when it arrived (``time.monotonic()``)."""

    state: wire.VehicleState
    recv_s: float
    count: int = 1


class Fleet:
    """Every vehicle heard on the state key expression, by vehicle id; undecodable payloads are
    counted (``bad``) with the last reason (``last_bad``), never raised."""

    def __init__(self, prefix: str = wire.DEFAULT_PREFIX):
        self.prefix = prefix
        self._lock = threading.Lock()
        self._heard: dict[int, Heard] = {}
        self._changes: list[tuple[int, wire.VehicleState]] = []
        self.bad = 0
        self.last_bad = ""
        self._sub = None

    def subscribe(self, session) -> Fleet:
        # keep the subscriber object: dropping it undeclares the subscription
        self._sub = session.declare_subscriber(wire.state_key_expr(self.prefix), self.on_sample)
        return self

    def close(self) -> None:
        if self._sub is not None:
            try:
                self._sub.undeclare()
            except Exception:  # session already closed
                pass
            self._sub = None

    def on_sample(self, sample) -> None:
        """Zenoh thread: decode one state sample and store it."""
        try:
            key = str(sample.key_expr)
            vid = wire.vehicle_id_from_key(key, self.prefix)
            st = wire.decode_state(sample.payload.to_bytes())
            if st.vehicle_id != vid:
                raise DecodeError(f"{key}: state of vehicle {st.vehicle_id} on another vehicle's key")
        except DecodeError as e:
            with self._lock:
                self.bad += 1
                self.last_bad = str(e)
            return
        now = time.monotonic()
        with self._lock:
            h = self._heard.get(vid)
            if h is None:
                self._heard[vid] = Heard(st, now)
            else:
                h.state, h.recv_s, h.count = st, now, h.count + 1
            self._changes.append((vid, st))

    def snapshot(self) -> dict[int, Heard]:
        with self._lock:
            return {vid: Heard(h.state, h.recv_s, h.count) for vid, h in self._heard.items()}

    def take_changes(self) -> list[tuple[int, wire.VehicleState]]:
        """States received since the last call, in arrival order."""
        with self._lock:
            out, self._changes = self._changes, []
        return out


# ----- the table -------------------------------------------------------------------------------


def _ids(v: tuple[int, ...]) -> str:
    return ",".join(str(i) for i in v) if v else "-"


def row(h: Heard, now_s: float) -> tuple[str, ...]:
    """One vehicle's table row (strings, in :data:`COLUMNS` order)."""
    s = h.state
    p = s.position_m
    ref = "-" if s.reference_m is None else f"{math.dist(p, s.reference_m):.2f}"
    return (
        str(s.vehicle_id),
        s.mission_state or "-",
        s.flight_mode or "-",
        "yes" if s.armed else "no",
        f"{p[0]:.2f},{p[1]:.2f},{p[2]:.2f}",
        ref,
        "yes" if s.target_lost else "no",
        _ids(s.peers_active),
        _ids(s.peers_avoided),
        str(sum(s.drops.values())),
        f"{max(0.0, now_s - h.recv_s):.1f}",
        s.last_error or "-",
    )


def rows(fleet: Fleet, now_s: float | None = None) -> list[tuple[str, ...]]:
    """Rows of every vehicle heard, by id."""
    now_s = time.monotonic() if now_s is None else now_s
    snap = fleet.snapshot()
    return [row(snap[vid], now_s) for vid in sorted(snap)]


def plain_table(table_rows: list[tuple[str, ...]]) -> str:
    """Space-aligned text: a header line, then one line per vehicle (no trailing spaces)."""
    cells = [COLUMNS, *table_rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(COLUMNS) - 1)]
    lines = []
    for r in cells:
        head = "  ".join(c.ljust(w) for c, w in zip(r[:-1], widths, strict=True))
        lines.append(f"{head}  {r[-1]}".rstrip())
    return "\n".join(lines)


def rich_table(table_rows: list[tuple[str, ...]], title: str):
    from rich import box
    from rich.table import Table

    t = Table(title=title, title_justify="left", box=box.SIMPLE_HEAD)
    for c in COLUMNS:
        # on a narrow terminal the id and state keep their width; the rest fold onto more lines
        keep = c in ("ID", "STATE")
        t.add_column(
            c,
            justify="right" if c in ("ID", "DROPS", "AGE_S") else "left",
            no_wrap=keep,
            min_width=(3 if c == "ID" else 6) if keep else None,
            overflow="fold",
        )
    for r in table_rows:
        style = "red" if r[1] in ("failsafe", "shutdown") else ("yellow" if r[6] == "yes" else None)
        t.add_row(*r, style=style)
    return t


def _title(fleet: Fleet, listen_s: float | None = None) -> str:
    n = len(fleet.snapshot())
    extra = f", {fleet.bad} undecodable ({fleet.last_bad})" if fleet.bad else ""
    when = time.strftime("%H:%M:%S")
    return f"flightd fleet: {n} vehicle(s) on {wire.state_key_expr(fleet.prefix)} at {when}{extra}"


# ----- flightd ctl status ----------------------------------------------------------------------


def cmd_status(args, bus_factory) -> int:
    """``flightd ctl status [--watch]``. ``bus_factory()`` opens the Zenoh session (a
    :class:`flightd.io.bus.Bus`), or raises. Exit 0; 1 when no vehicle was heard (without
    ``--watch``) or the session cannot be opened."""
    try:
        bus = bus_factory()
    except Exception as exc:
        print(f"cannot open a Zenoh session: {exc}", file=sys.stderr)
        return 1
    fleet = Fleet()
    stop = threading.Event()

    def on_signal(signum, frame):
        stop.set()

    old = signal.signal(signal.SIGTERM, on_signal)
    try:
        fleet.subscribe(bus.session)
        tty = sys.stdout.isatty()
        if not args.watch:
            listen_s = STATUS_LISTEN_S if args.timeout is None else args.timeout
            stop.wait(listen_s)
            table_rows = rows(fleet)
            if tty:
                from rich.console import Console

                Console().print(rich_table(table_rows, _title(fleet)))
            else:
                print(plain_table(table_rows), flush=True)
            if not table_rows:
                print(f"no vehicle heard on {wire.state_key_expr()} within {listen_s:g} s", file=sys.stderr)
                return 1
            return 0
        try:
            if tty:
                _watch_rich(fleet, stop)
            else:
                _watch_plain(fleet, stop)
        except KeyboardInterrupt:
            pass
        return 0
    finally:
        signal.signal(signal.SIGTERM, old)
        fleet.close()
        bus.close()


def _watch_rich(fleet: Fleet, stop: threading.Event) -> None:
    from rich.live import Live

    with Live(rich_table(rows(fleet), _title(fleet)), auto_refresh=False) as view:
        while not stop.wait(WATCH_PERIOD_S):
            view.update(rich_table(rows(fleet), _title(fleet)), refresh=True)


def _watch_plain(fleet: Fleet, stop: threading.Event) -> None:
    # not a terminal: one block per second, a title line then the table, blocks separated by a
    # blank line
    while not stop.wait(1.0):
        print(f"# {_title(fleet)}\n{plain_table(rows(fleet))}\n", flush=True)


# ----- acknowledgements of flightd ctl COMMAND ----------------------------------------------------


class Acks:
    """Watches the states around a command to tell which vehicles acted on it.

    The daemon publishes no acknowledgement of a command, so this infers one from the state
    stream: a vehicle *acted* when its mission state changed after the command was sent, and
    *refused* when its ``last_error`` changed to a text naming the command (the daemon reports
    "start ignored in state track" and the like there). A vehicle that was heard but did neither
    is reported as heard only: the command may have reached it without changing its state
    (``start`` when already started), or not at all.
    """

    def __init__(self, session, vehicle_id: int | None, prefix: str = wire.DEFAULT_PREFIX):
        self.vehicle_id = vehicle_id
        self.fleet = Fleet(prefix).subscribe(session)
        self.before: dict[int, wire.VehicleState] = {}

    def mark_sent(self, settle_s: float = 1.0) -> None:
        """Call right before the command goes out: the states heard so far are the 'before'.

        Waits up to ``settle_s`` for them: until the targeted vehicle was heard, or (``--all``)
        until some vehicle was heard and no new one for a few state periods."""
        deadline = time.monotonic() + settle_s
        seen, quiet_since = 0, time.monotonic()
        while time.monotonic() < deadline:
            heard = self.fleet.snapshot()
            if self.vehicle_id is not None and self.vehicle_id in heard:
                break
            if len(heard) != seen:
                seen, quiet_since = len(heard), time.monotonic()
            elif self.vehicle_id is None and seen and time.monotonic() - quiet_since > 0.25:
                break
            time.sleep(0.02)
        self.before = {vid: h.state for vid, h in self.fleet.snapshot().items()}
        self.fleet.take_changes()

    def _targets(self, heard) -> list[int]:
        if self.vehicle_id is not None:
            return [self.vehicle_id]
        return sorted(set(self.before) | set(heard))

    def collect(self, command: str, wait_s: float = ACK_WAIT_S) -> dict[int, str]:
        """``{vehicle id: verdict line}`` after watching up to ``wait_s`` (less once every
        targeted vehicle acted or refused)."""
        outcome: dict[int, str] = {}
        last: dict[int, wire.VehicleState] = {}
        deadline = time.monotonic() + wait_s
        while True:
            for vid, st in self.fleet.take_changes():
                last[vid] = st
                if vid in outcome or (self.vehicle_id is not None and vid != self.vehicle_id):
                    continue
                prev = self.before.get(vid)
                if prev is not None and st.mission_state != prev.mission_state:
                    outcome[vid] = f"acted: {prev.mission_state} -> {st.mission_state}"
                elif (
                    st.last_error
                    and command in st.last_error
                    and (prev is None or st.last_error != prev.last_error)
                ):
                    outcome[vid] = f"refused: {st.last_error}"
            targets = self._targets(last)
            if (targets and all(v in outcome for v in targets)) or time.monotonic() >= deadline:
                break
            time.sleep(0.02)
        self.fleet.close()
        for vid in self._targets(last):
            if vid in outcome:
                continue
            st = last.get(vid) or self.before.get(vid)
            if st is None:
                outcome[vid] = f"not heard on {wire.state_key(vid, self.fleet.prefix)} within {wait_s:g} s"
            elif vid not in last:
                outcome[vid] = f"silent since the command (last state {st.mission_state})"
            elif vid not in self.before:
                outcome[vid] = f"heard (state {st.mission_state}); no earlier state to compare"
            else:
                outcome[vid] = f"heard, state unchanged ({st.mission_state})"
        return outcome

    def report(self, command: str, out=None, wait_s: float = ACK_WAIT_S) -> dict[int, str]:
        """Print one line per targeted vehicle (``vehicle N: verdict``) and return the verdicts."""
        out = out or sys.stdout
        outcome = self.collect(command, wait_s)
        if not outcome:
            print(
                f"no vehicle heard on {wire.state_key_expr(self.fleet.prefix)} within {wait_s:g} s", file=out
            )
        for vid in sorted(outcome):
            print(f"vehicle {vid}: {outcome[vid]}", file=out)
        return outcome
