"""What comes in over Zenoh: decoding, counting bad payloads, de-duplicating commands.

Threads: :meth:`LatestSlot.on_sample` runs on Zenoh's receiving thread (own and target mocap
go straight from there to the control thread, no hop through the event loop);
:meth:`LatestSlot.wait_arrival` and :meth:`MocapInput.take` (or the compiled poll, which pops
:attr:`LatestSlot.box` itself) run on the control thread; the
:class:`Inputs` handlers (``on_peer_state``, ``on_peer_alive``, ``on_command``,
``on_debug``) run on the event loop: the Bus delivers commands and liveliness there, and peer
states wait in a queue that each reader of the peer table drains first
(:meth:`Inputs.take_peer_states`), so they cost no wake-up of the loop of their own.

Nothing here decides anything: a decoded command goes to the callback the daemon gives (the
supervisor's command inbox), a stall request to the control loop's, a peer's state into the
peer table; a bad payload is counted in :class:`DropCounter` and dropped.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable

from flightd.errors import DecodeError
from flightd.io import plausibility as pl
from flightd.io import rtsched, wire
from flightd.io.cdr import decode_pose_values
from flightd.vehicle.state import PeerTable
from flightd.vehicle.timing import Ring

log = logging.getLogger("flightd.daemon")

DEBUG_KEY_FMT = "flightd/{vid}/debug"

#: own published states remembered to recognise their echo (the gate's stamp window)
OWN_ECHO_WINDOW = 64

#: commands remembered for de-duplication (``flightd ctl`` sends each one a few times)
SEEN_COMMANDS = 256

#: state keys whose parsed vehicle id is remembered (one per vehicle id at most; a guard)
KEY_VIDS = 256


def debug_key(vehicle_id: int) -> str:
    """Test hook key: JSON ``{"command": "debug_stall", "seconds": S}``, honoured only with
    ``debug.allow_stall: true``."""
    return DEBUG_KEY_FMT.format(vid=int(vehicle_id))


class DropCounter:
    """Bad payloads per source (a key or a name), and per source and reason code. Counted from
    the event loop and the control thread; each source is counted by one of them.

    The snapshot holds ``source`` → all drops of it and, for drops counted with a reason code,
    ``"source:reason"`` → those of that reason (e.g. ``mocap/uav1/pose:too_fast``)."""

    def __init__(self, vehicle_id: int):
        self.vid = vehicle_id
        self._counts: dict[str, int] = {}

    def count(self, source: str, why: str, reason: str = "") -> None:
        """Count one bad payload from ``source`` (``why``: a sentence; ``reason``: a short code,
        counted apart when given); log the first few of each and then every 100th."""
        n = self._counts.get(source, 0) + 1
        self._counts[source] = n
        if reason:
            sub = f"{source}:{reason}"
            n = self._counts.get(sub, 0) + 1
            self._counts[sub] = n
        if n <= 3 or n % 100 == 0:
            log.warning("vehicle %d dropped payload #%d from %s: %s", self.vid, n, source, why)

    def snapshot(self) -> dict[str, int]:
        """A copy of the counts."""
        return dict(self._counts)


class LatestSlot:
    """The newest sample of one Zenoh key for the control thread, and its wake-up.

    :meth:`on_sample` runs on Zenoh's receiving thread and does the least it can there: it
    keeps the sample object with its arrival (``time.monotonic()``), replacing one not yet
    taken (counted in ``overwritten``, a statistic), and wakes the control thread only when
    that thread is waiting in :meth:`wait_arrival`. The payload is read and decoded where it
    is taken (:meth:`MocapInput.take`, the control thread). ``intervals``: keep the arrival
    intervals (``intervals_s``; the own stream's regularity is reported, the target's is not).

    One sample at most is kept (a payload may share Zenoh's receive buffer: one slot holds
    at most one of them). The hand-over needs no lock: the one-element deque's append and
    pop, and the waiter list's pop and remove, are each one atomic operation under the GIL.
    """

    def __init__(self, *, intervals: bool = True):
        self._box: deque[tuple[object, float]] = deque(maxlen=1)
        #: holds the control thread's wake lock while it waits; emptied by whoever disarms
        self._waiters: list[threading.Lock] = []
        #: a binary semaphore: held except between a sample's release and the waiter's acquire
        self._wake = threading.Lock()
        self._wake.acquire()
        self.received = 0
        self.overwritten = 0
        #: arrival (monotonic s) of the newest sample received, taken or not; -inf before any
        self.newest_arrival_s = -math.inf
        #: recent arrival intervals (s): how regular the stream is where the daemon sees it
        self.intervals_s = Ring(6000) if intervals else None

    def on_sample(self, sample) -> None:
        """Zenoh's receiving thread: keep ``sample`` (a ``zenoh.Sample``, or anything with
        ``.payload.to_bytes()``) and its arrival; wake a waiting control thread."""
        t = time.monotonic()
        box = self._box
        if box:
            self.overwritten += 1
        box.append((sample, t))  # the item first: whoever sees the new arrival finds it
        self.received += 1
        last = self.newest_arrival_s
        self.newest_arrival_s = t
        iv = self.intervals_s
        if iv is not None and last > -math.inf:
            iv.append(t - last)
        if self._waiters:
            try:
                w = self._waiters.pop()
            except IndexError:  # the waiter disarmed itself meanwhile
                return
            w.release()

    @property
    def box(self) -> deque:
        """The one-element deque of :meth:`take` (the compiled mocap poll pops it itself)."""
        return self._box

    def take(self) -> tuple[object, float] | None:
        """``(sample, arrival_s)`` of the newest sample not yet taken, or None (one thread)."""
        try:
            return self._box.pop()
        except IndexError:
            return None

    def wait_arrival(self, open_s: float, deadline_s: float) -> bool:
        """Control thread: wait until a sample that arrived at or after monotonic ``open_s``
        is in, or until ``deadline_s``; returns whether one is. Each wait is one lock acquire
        with a timeout (no Python runs while it blocks, and the GIL is free); a sample that
        arrived before ``open_s`` wakes it, and it waits on. Armed first, then looked: a
        sample landing in between is seen by the look or releases the lock."""
        wake = self._wake
        while not self.newest_arrival_s >= open_s:
            timeout_s = deadline_s - time.monotonic()
            if timeout_s <= 0:
                return False
            self._waiters.append(wake)
            if self.newest_arrival_s >= open_s or not wake.acquire(timeout=timeout_s):
                self._disarm(wake)
        return True

    def _disarm(self, wake: threading.Lock) -> None:
        """Take the waiter back; if :meth:`on_sample` took it meanwhile, its release is under
        way: take that, so the lock is held again and the next wait is not woken by it."""
        try:
            self._waiters.remove(wake)
        except ValueError:
            wake.acquire()


class MocapInput:
    """One mocap body's stream (``key``): Zenoh's thread fills :attr:`slot`, the control thread
    takes the newest pose decoded. ``intervals``: keep the stream's arrival intervals."""

    def __init__(self, key: str, drops: DropCounter, *, intervals: bool = True):
        self.key = key
        self.slot = LatestSlot(intervals=intervals)
        self._drops = drops

    def take(self) -> tuple[float, tuple, tuple, float] | None:
        """``(stamp_s, position_m (3,) ENU, q (4,) [w, x, y, z], arrival_s)`` of the newest
        sample not yet taken; None when there is none or it does not decode (counted)."""
        item = self.slot.take()
        if item is None:
            return None
        return self.decode(item)

    def decode(self, item: tuple[object, float]) -> tuple[float, tuple, tuple, float] | None:
        """:meth:`take` of an ``item`` already taken from the slot (``(sample, arrival_s)``, e.g.
        one the compiled poll handed back): the decoded pose, or None (counted)."""
        sample, recv_s = item
        try:
            stamp_s, _, p, q = decode_pose_values(sample.payload.to_bytes())
        except DecodeError as exc:
            self._drops.count(self.key, str(exc), "decode")
            return None
        except Exception as exc:  # anything else a hostile payload (or no payload) provokes
            self._drops.count(self.key, f"{type(exc).__name__}: {exc}", "decode")
            return None
        return stamp_s, p, q, recv_s


class Inputs:
    """The vehicle's Zenoh inputs (see module docstring).

    ``on_command(command)``: a new, decoded command name (repeats dropped);
    ``on_stall(seconds)``: a valid ``debug_stall`` request when ``debug.allow_stall`` is set;
    ``log_record(topic, record)`` and ``log_every(topic, every, record, key)``: the flight log.
    """

    def __init__(
        self,
        cfg,
        *,
        on_command: Callable[[str], None],
        on_stall: Callable[[float], None],
        log_record: Callable[[str, dict], None],
        log_every: Callable[..., None],
    ):
        self.cfg = cfg
        self.vid = cfg.vehicle_id
        self.drops = DropCounter(self.vid)
        self.own_mocap = MocapInput(cfg.mocap_self_key, self.drops)
        self.target_mocap = MocapInput(cfg.mocap_target_key, self.drops, intervals=False)
        #: filled here; the planner applies its lost-peer rules and reads it
        self.peers = PeerTable(cfg.peers, cfg.safety.peer_timeout_s, cfg.safety.peer_forget_s)
        m = cfg.mocap
        #: peer states that cannot be true (another vehicle's id, an impostor of ours, a jump)
        self.peer_gate = pl.PeerStateGate(
            self.vid,
            max_speed_m_s=m.max_speed_m_s,
            arena_min_m=tuple(m.arena_min_m),
            arena_max_m=tuple(m.arena_max_m),
            position_noise_m=m.position_noise_m,
            max_stamp_lead_s=m.max_stamp_lead_s,
            bridge_s=m.jump_bridge_s,
            replay_window=m.replay_window,
            own_window=OWN_ECHO_WINDOW,
        )
        self._peer_jump_since: dict[int, float] = {}
        #: state keys seen and their vehicle ids (a key is parsed once, not per state)
        self._key_vids: dict[str, int] = {}
        self._own_state_key = wire.state_key(self.vid)
        #: the encoded states we published lately (as many as the gate remembers stamps of)
        self._own_payloads: deque[bytes] = deque(maxlen=OWN_ECHO_WINDOW)
        self._on_command = on_command
        self._on_stall = on_stall
        self._log = log_record
        self._log_every = log_every
        self._seen_cmds: deque = deque(maxlen=SEEN_COMMANDS)
        self._zenoh_rt_tids: set[int] = set()
        self._zenoh_rt_refused = False
        #: the peer states' :class:`~flightd.io.bus.SampleQueue` (the daemon attaches it)
        self.peer_queue = None

    # -- handlers (event loop) ----------------------------------------------------------------

    def take_peer_states(self) -> None:
        """Apply the peer states queued since the last call, oldest first (event loop). Every
        reader of :attr:`peers` calls this right before it reads, so it sees each state that
        has arrived by then; the peer table keeps each state's arrival time on Zenoh's thread,
        so the timeouts count from the arrival, not from here."""
        q = self.peer_queue
        if q is not None:
            q.drain()

    def on_peer_state(self, key: str, payload: bytes, recv_s: float) -> None:
        """A state on a peer's key, or on our own (an impostor unless it is our own echo)."""
        gate = self.peer_gate
        if key == self._own_state_key and payload in self._own_payloads:
            # Byte for byte a state we published, so its stamp is one of ours: the gate would
            # call it our echo. Said without decoding it.
            gate.rejected[pl.OWN_ECHO] += 1
            gate.detail = ""
            return
        try:
            vid = self._key_vids.get(key)
            if vid is None:
                vid = wire.vehicle_id_from_key(key)
                if len(self._key_vids) < KEY_VIDS:
                    self._key_vids[key] = vid
            state_vid, stamp_s, mission_state, position_m, q, in_air, healthy = wire.decode_peer_state(
                payload
            )
        except Exception as exc:
            self.drops.count(key, str(exc), "decode")
            return
        why = gate.check(vid, state_vid, stamp_s, position_m, q, recv_s)
        if not healthy and vid in gate.gates:
            # An unhealthy peer's position is no measurement (before its first mocap it says the
            # origin): its motion is not judged, and its next healthy state starts a new track.
            gate.gates[vid].reset()
        if why:
            if why == pl.OWN_ECHO:
                return
            if why == pl.REJECT_JUMP and vid in gate.gates:
                # A peer whose track jumped (its own mocap re-established) is lost to us meanwhile
                # (its last position avoided); after peer_timeout_s its new track is taken:
                # refusing a true peer for good would leave a stale obstacle where the vehicle
                # no longer is.
                since = self._peer_jump_since.setdefault(vid, recv_s)
                if recv_s - since > self.cfg.safety.peer_timeout_s:
                    gate.gates[vid].reset()
                    self._peer_jump_since.pop(vid, None)
                    log.warning(
                        "vehicle %d: peer %d track re-taken after a jump: %s", self.vid, vid, gate.detail
                    )
            self.drops.count(key, gate.detail, why)
            return
        if self._peer_jump_since:
            self._peer_jump_since.pop(vid, None)
        if self.peers.update_state(vid, position_m, in_air, mission_state, recv_s):
            self._log_every(
                "/peers",
                3,
                {
                    "vehicle_id": vid,
                    "position_m": list(position_m),
                    "in_air": in_air,
                    "mission_state": mission_state,
                },
                key=f"peer{vid}",
            )

    def note_published(self, stamp_s: float, payload: bytes | None = None) -> None:
        """Our own state message stamped ``stamp_s`` (encoded: ``payload``) is going out: its
        echo on our key is not an impostor."""
        self.peer_gate.published(stamp_s)
        if payload is not None:
            self._own_payloads.append(bytes(payload))

    def on_peer_alive(self, key: str, alive: bool) -> None:
        try:
            vid = wire.vehicle_id_from_key(key)
        except DecodeError as exc:
            self.drops.count(key, str(exc))
            return
        if vid != self.vid and self.peers.set_alive(vid, alive, time.monotonic()):
            log.info("vehicle %d: peer %d liveliness %s", self.vid, vid, "up" if alive else "gone")
            self._log("/peers", {"vehicle_id": vid, "alive": alive})

    def on_command(self, key: str, payload: bytes, recv_s: float) -> None:
        try:
            cmd = wire.decode_command(payload)
        except Exception as exc:
            self.drops.count(key, str(exc))
            return
        ident = (cmd.sender, cmd.seq, cmd.command)
        if ident in self._seen_cmds:
            return  # a repeat of one we have (ctl sends each command a few times)
        self._seen_cmds.append(ident)
        log.info("vehicle %d: command %s from %s (seq %d)", self.vid, cmd.command, cmd.sender, cmd.seq)
        self._log(
            "/events", {"event": "command", "command": cmd.command, "sender": cmd.sender, "seq": cmd.seq}
        )
        self._on_command(cmd.command)

    def on_debug(self, key: str, payload: bytes, recv_s: float) -> None:
        try:
            obj = json.loads(bytes(payload).decode("utf-8"))
            if not isinstance(obj, dict) or obj.get("command") != "debug_stall":
                raise ValueError('expected {"command": "debug_stall", "seconds": S}')
            secs = obj.get("seconds")
            if isinstance(secs, bool) or not isinstance(secs, int | float) or not 0 < secs <= 10:
                raise ValueError(f"seconds must be a number in (0, 10], got {secs!r}")
        except Exception as exc:
            self.drops.count(key, str(exc))
            return
        if not self.cfg.allow_stall:
            self.drops.count(key, "debug_stall refused: debug.allow_stall is false")
            return
        self._on_stall(float(secs))

    # -- Zenoh's threads ----------------------------------------------------------------------

    def boost_zenoh_threads(self) -> None:
        """With a real-time control thread, Zenoh's threads run one above it: own mocap comes
        through them and their work per sample is tiny, so they preempt a tick rather than make
        the next tick's sample late (benchmarks/RESULTS.md has the comparison). Zenoh starts
        threads lazily (a link per peer): call this now and then to pick up new ones."""
        prio = self.cfg.control.realtime_priority
        if prio <= 0 or self._zenoh_rt_refused:
            return
        try:
            names = rtsched.boost_zenoh_threads(min(99, prio + 1), self._zenoh_rt_tids)
        except rtsched.RealtimeError as exc:
            self._zenoh_rt_refused = True
            log.warning("vehicle %d: Zenoh threads stay at normal priority: %s", self.vid, exc)
            return
        if names:
            log.info("vehicle %d: SCHED_FIFO %d for Zenoh threads %s", self.vid, min(99, prio + 1), names)
