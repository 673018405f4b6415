"""Fused state the daemon flies on: mocap tracks (self, target) and the peer table. Pure, no I/O.

Times are the daemon's monotonic clock in seconds (``time.monotonic()``), passed in by the
caller so that every rule here is testable without sleeping. Positions ENU metres. Threads: the
mocap tracks belong to the control thread; the peer table is changed under the daemon's peer
lock (by the event loop or the planner's thread) and read by the event loop without it, each
field once per reading (:meth:`PeerTable.avoided`).

Velocity of a mocap body is a first-order low-pass over finite differences of the positions,
with the differences taken over the *publisher's* stamps (the mocap clock, which does not jitter
with our scheduling): ``v += a (Δp/Δt - v)``, ``a = Δt / (τ + Δt)``. After a gap longer than
``MAX_GAP_S`` the filter restarts from the next difference, so a dropout does not produce a
spike. A sample whose stamp does not advance (a frozen mocap stream repeating the same pose) is
counted but does not refresh the track: frozen data is stale data.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from math import isfinite

import numpy as np

from flightd.control.velocity import MAX_GAP_S  # the lag compensator restarts with it
from flightd.geometry.quaternion import as_floats
from flightd.numeric import all_finite

#: how far a sample's stamp may run ahead of the time that passed on our clock, s
MAX_STAMP_LEAD_S = 0.5
#: the fastest a tracked body can plausibly move between two samples, m/s
MAX_SPEED_M_S = 20.0
#: consecutive samples with older stamps after which the track restarts from them
RESYNC_AFTER = 30


class MocapTrack:
    """Latest pose of one mocap body with freshness and a filtered velocity.

    ``position_m`` (3,) ENU, ``q`` (4,) [w,x,y,z] FLU→ENU, ``velocity_m_s`` (3,) ENU: fresh
    arrays built on each read from :attr:`snapshot` (None before the first sample).
    ``received_s``: our monotonic time of the last sample that brought new data.

    One thread updates, others read: every update replaces :attr:`snapshot` as one tuple, so a
    reader never sees the position of one sample with the attitude of another. The math is on
    plain floats because the control tick runs it cold at 100 Hz (see
    :mod:`flightd.geometry.quaternion`).
    """

    def __init__(self, velocity_tau_s: float = 0.04):
        self.velocity_tau_s = float(velocity_tau_s)
        #: ``(position (x, y, z), q (w, x, y, z), velocity (x, y, z))`` of the newest sample taken
        self.snapshot: tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]] | None = None
        self.stamp_s: float | None = None
        self.received_s: float | None = None
        self.samples = 0
        self.repeats = 0
        self.last_reject = ""
        self._have_velocity = False
        self._older = 0

    @property
    def position_m(self) -> np.ndarray | None:
        s = self.snapshot
        return None if s is None else np.array(s[0])

    @property
    def q(self) -> np.ndarray | None:
        s = self.snapshot
        return None if s is None else np.array(s[1])

    @property
    def velocity_m_s(self) -> np.ndarray:
        s = self.snapshot
        return np.zeros(3) if s is None else np.array(s[2])

    def update(self, stamp_s: float, position_m, q, now_s: float) -> bool:
        """Take one sample (``position_m`` 3 and ``q`` 4 numbers: tuples or arrays). Returns
        False (and keeps the old data) when it is refused; then :attr:`last_reject` says why
        ("repeat" for a frozen stream, else a sentence).

        Refused: non-finite values; a stamp that does not advance (frozen stream); a stamp that
        jumps ahead of our own clock by more than ``MAX_STAMP_LEAD_S`` (it would lock out every
        later real sample); a jump implying more than ``MAX_SPEED_M_S``. After
        ``RESYNC_AFTER`` consecutive samples with older stamps the track restarts from them, so
        one bad sample that did get in cannot freeze the track for good.
        """
        self.last_reject = ""
        try:
            p = as_floats(position_m)
            qa = as_floats(q)
        except (TypeError, ValueError):
            p = qa = ()
        if len(p) != 3 or len(qa) != 4 or not all_finite(p + qa):
            self.last_reject = "non-finite or malformed pose"
            return False
        if not math.isfinite(stamp_s):
            self.last_reject = "non-finite stamp"
            return False
        if self.stamp_s is not None and self.received_s is not None:
            if stamp_s == self.stamp_s:
                self.repeats += 1
                self.last_reject = "repeat"
                return False
            if stamp_s < self.stamp_s:
                self._older += 1
                if self._older < RESYNC_AFTER:
                    self.last_reject = f"stamp {stamp_s:.3f} older than {self.stamp_s:.3f}"
                    return False
                self._restart()
            else:
                lead = (stamp_s - self.stamp_s) - (now_s - self.received_s)
                if lead > MAX_STAMP_LEAD_S:
                    self.last_reject = f"stamp {lead:.2f} s ahead of the stream"
                    return False
        snap = self.snapshot
        v = (0.0, 0.0, 0.0) if snap is None else snap[2]
        if snap is not None and self.stamp_s is not None:
            (x0, y0, z0) = snap[0]
            dt = stamp_s - self.stamp_s
            dx, dy, dz = p[0] - x0, p[1] - y0, p[2] - z0
            jump = math.sqrt(dx * dx + dy * dy + dz * dz)
            if dt <= MAX_GAP_S and jump / dt > MAX_SPEED_M_S:
                self.last_reject = f"jump of {jump:.2f} m in {dt:.3f} s"
                return False
            raw = (dx / dt, dy / dt, dz / dt)
            if dt > MAX_GAP_S or not self._have_velocity:
                # Restart: one raw difference after a gap is better than a filter full of stale data.
                v = raw if dt <= MAX_GAP_S else (0.0, 0.0, 0.0)
                self._have_velocity = dt <= MAX_GAP_S
            else:
                a = dt / (self.velocity_tau_s + dt)
                v = (v[0] + a * (raw[0] - v[0]), v[1] + a * (raw[1] - v[1]), v[2] + a * (raw[2] - v[2]))
        self._older = 0
        self.snapshot = (p, qa, v)
        self.stamp_s = float(stamp_s)
        self.received_s = float(now_s)
        self.samples += 1
        return True

    def restart(self) -> None:
        """Forget the track: the next sample starts it again (the caller re-established it)."""
        self._restart()
        self.received_s = None

    def _restart(self) -> None:
        self.snapshot = None
        self.stamp_s = None
        self._have_velocity = False
        self._older = 0

    def age_s(self, now_s: float) -> float:
        """Seconds since the last new sample (inf when none yet)."""
        return math.inf if self.received_s is None else now_s - self.received_s

    def fresh(self, now_s: float, timeout_s: float) -> bool:
        return self.age_s(now_s) <= timeout_s


@dataclass
class PeerInfo:
    """What we know of one peer. ``position_m`` (3,) ENU is its last published position."""

    vehicle_id: int
    position_m: np.ndarray | None = None
    in_air: bool = False
    mission_state: str = ""
    state_received_s: float | None = None
    alive: bool | None = None  # None: no liveliness information yet
    alive_changed_s: float | None = None
    lost_since_s: float | None = None
    lost_reason: str = ""


def _finite_position(position_m) -> np.ndarray | None:
    """Our own float64 (3,) copy of a peer's position, or None unless it is three finite
    numbers. The peer decoder's list of three floats is taken without NumPy's shape checks."""
    if type(position_m) is list and len(position_m) == 3:
        x, y, z = position_m
        if type(x) is float and type(y) is float and type(z) is float:
            return np.array(position_m) if isfinite(x) and isfinite(y) and isfinite(z) else None
    p = np.array(position_m, dtype=float)
    if p.shape != (3,):
        return None
    x, y, z = p.tolist()
    return p if isfinite(x) and isfinite(y) and isfinite(z) else None


class PeerTable:
    """The peers of the fleet and the lost-peer rules.

    - A peer is **active** (in the planner) when its liveliness token is present (or not yet
      reported), its state is fresher than ``timeout_s`` and it says it is in the air.
    - A peer that was active and is lost (token gone, or state stale) is dropped from the
      planner at once, so the formation re-forms for the rest, but its **last known position
      is still avoided** (an obstacle at safety distance) until it is seen on the ground
      (fresh state with ``in_air`` false) or ``forget_s`` has passed since it was lost.
    """

    def __init__(self, peer_ids, timeout_s: float, forget_s: float):
        self.timeout_s = float(timeout_s)
        self.forget_s = float(forget_s)
        self.peers: dict[int, PeerInfo] = {int(v): PeerInfo(int(v)) for v in peer_ids}

    def update_state(
        self, vehicle_id: int, position_m, in_air: bool, mission_state: str, now_s: float
    ) -> bool:
        """A decoded VehicleState from a peer. Returns False for an id that is not our peer."""
        info = self.peers.get(vehicle_id if type(vehicle_id) is int else int(vehicle_id))
        if info is None:
            return False
        p = _finite_position(position_m)
        if p is None:
            return False
        info.position_m = p
        info.in_air = bool(in_air)
        info.mission_state = mission_state
        info.state_received_s = now_s
        return True

    def set_alive(self, vehicle_id: int, alive: bool, now_s: float) -> bool:
        info = self.peers.get(int(vehicle_id))
        if info is None:
            return False
        info.alive = bool(alive)
        info.alive_changed_s = now_s
        return True

    def _state_fresh(self, info: PeerInfo, now_s: float) -> bool:
        return info.state_received_s is not None and now_s - info.state_received_s <= self.timeout_s

    def _is_active(self, info: PeerInfo, now_s: float) -> bool:
        return info.alive is not False and self._state_fresh(info, now_s) and info.in_air

    # refresh, active and avoided run for every planner step and state message: they spell out
    # _state_fresh and _is_active in place (the same conditions) rather than call them per peer.

    def refresh(self, now_s: float) -> list[str]:
        """Apply the rules at ``now_s``; returns one event sentence per change (for the log)."""
        events = []
        timeout_s = self.timeout_s
        for info in self.peers.values():
            received_s = info.state_received_s
            fresh = received_s is not None and now_s - received_s <= timeout_s
            if info.alive is not False and fresh and info.in_air:  # active
                if info.lost_since_s is not None:
                    events.append(f"peer {info.vehicle_id} back in the formation")
                info.lost_since_s = None
                info.lost_reason = ""
                continue
            if info.lost_since_s is not None and fresh and not info.in_air:
                events.append(f"peer {info.vehicle_id} seen on the ground: no longer avoided")
                info.lost_since_s = None
                info.lost_reason = ""
                continue
            if info.lost_since_s is None and info.position_m is not None and received_s is not None:
                # Only a peer we have seen flying can be "lost"; one on the ground is simply absent.
                if info.in_air and (info.alive is False or not fresh):
                    info.lost_since_s = now_s
                    info.lost_reason = "liveliness gone" if info.alive is False else "state stale"
                    events.append(
                        f"peer {info.vehicle_id} lost ({info.lost_reason}): dropped from the planner, "
                        "avoiding its last known position"
                    )
        return events

    def active(self, now_s: float) -> dict[int, np.ndarray]:
        """Peers for the planner: id → last position (3,) ENU."""
        timeout_s = self.timeout_s
        return {
            v: i.position_m
            for v, i in self.peers.items()
            if i.alive is not False
            and i.state_received_s is not None
            and now_s - i.state_received_s <= timeout_s
            and i.in_air
        }

    def avoided(self, now_s: float) -> dict[int, np.ndarray]:
        """Lost peers whose last known position is still an obstacle: id → position (3,) ENU."""
        out = {}
        for v, i in self.peers.items():
            # read once: the event loop reads this without the peer lock while the planner's
            # thread may clear it (PeerTable.refresh), which a second read would find None
            lost_since_s = i.lost_since_s
            if lost_since_s is None or i.position_m is None:
                continue
            received_s = i.state_received_s
            seen_on_ground = received_s is not None and now_s - received_s <= self.timeout_s and not i.in_air
            if seen_on_ground or now_s - lost_since_s > self.forget_s:
                continue
            out[v] = i.position_m
        return out

    def summary(self, now_s: float) -> str:
        """``active=[2,3] avoided=[4]`` for the published state and the log."""
        return f"active={sorted(self.active(now_s))} avoided={sorted(self.avoided(now_s))}"


def formation_slot(own_id: int, active_peer_ids) -> int:
    """Own slot in the re-formed formation: rank of our id among the vehicles still flying."""
    ids = sorted({int(own_id), *(int(v) for v in active_peer_ids)})
    return ids.index(int(own_id))
