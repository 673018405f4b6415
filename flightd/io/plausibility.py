"""Plausibility gates for decoded inputs: physically impossible mocap poses, and peer states that
claim another vehicle's id. Pure: no I/O, no clock, no configuration; every limit is passed in.

Runs on the thread that decodes the input (the control thread for own mocap, the event loop for
the target and the peers); one gate per source, not shared between threads.

A decoder (:mod:`flightd.io.cdr`, :mod:`flightd.io.wire`) answers "is this a well-formed
message?"; a gate answers "can this message be true, given the ones before it?". Each refusal
has a short reason code (the ``REJECT_*`` constants, for counters) and a sentence naming the
numbers (:attr:`PoseGate.detail`, for logs). ``docs/input-validation.md`` describes them all.

Frames and units: positions ENU metres, quaternions ``[w, x, y, z]``, stamps in the publisher's
seconds, ``recv_s`` in the caller's monotonic seconds.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence

from flightd.numeric import all_finite

#: a number is NaN or infinite
REJECT_NON_FINITE = "non_finite"
#: the quaternion is not of unit norm (within the gate's tolerance)
REJECT_QUATERNION = "bad_quaternion"
#: the position lies outside the arena box
REJECT_OUTSIDE_ARENA = "outside_arena"
#: the very sample accepted last, again (a frozen stream; stale, not hostile)
REJECT_REPEAT = "repeat"
#: the stamp of the last accepted sample with another pose (two publishers on one key)
REJECT_CONFLICT = "conflicting_stamp"
#: a bit-identical copy of an earlier accepted sample
REJECT_REPLAY = "replay"
#: the stamp is older than the last accepted one
REJECT_BACKWARDS = "backwards"
#: the stamp ran ahead of the time that passed on the receiver's clock
REJECT_AHEAD = "stamp_ahead"
#: the move from the last accepted sample needs more than the speed limit
REJECT_TOO_FAST = "too_fast"
#: after a too-fast sample, no plausible one came within the bridge time: the track jumped
REJECT_JUMP = "jump"

POSE_REASONS = (
    REJECT_NON_FINITE,
    REJECT_QUATERNION,
    REJECT_OUTSIDE_ARENA,
    REJECT_REPEAT,
    REJECT_CONFLICT,
    REJECT_REPLAY,
    REJECT_BACKWARDS,
    REJECT_AHEAD,
    REJECT_TOO_FAST,
    REJECT_JUMP,
)

#: the state of vehicle A arrived on the key of vehicle B
REJECT_ID_MISMATCH = "id_mismatch"
#: a state with our own id, on our own key, that we did not publish
REJECT_IMPOSTOR = "impostor"
#: our own state, echoed back by the bus (not an error: the caller ignores it)
OWN_ECHO = "own_echo"

PEER_REASONS = (REJECT_ID_MISMATCH, REJECT_IMPOSTOR, OWN_ECHO, *POSE_REASONS)


def _floats(v: Sequence[float], n: int) -> tuple[float, ...] | None:
    try:
        t = tuple(map(float, v))
    except (TypeError, ValueError):
        return None
    return t if len(t) == n else None


class PoseGate:
    """Refuses poses of one tracked body that cannot be true.

    Limits:

    - ``max_speed_m_s``: the fastest the body can move; a sample further from the last accepted
      one than ``max_speed_m_s * dt + position_noise_m`` (``dt`` from the stamps) is too fast;
    - ``arena_min_m``, ``arena_max_m``: ENU corners of the volume the mocap system sees (a pose
      outside it was not measured);
    - ``max_stamp_lead_s``: how far the stamps may advance beyond the time that passed on the
      receiver's clock (one sample stamped far in the future would make every true sample after
      it look older);
    - ``bridge_s``: after a too-fast sample, a plausible sample within this many stamp seconds
      of the last accepted one clears it (a one-frame spike). Past it the gate reports
      :data:`REJECT_JUMP` for every sample until :meth:`reset`: a body that jumped (re-identified,
      or a second publisher) is a fault for the caller, never re-synced silently;
    - ``replay_window``: how many accepted samples are remembered to recognise a replay;
    - ``quat_norm_tol``: the largest ``| |q| - 1 |`` accepted.

    Raises ValueError for limits that make no sense (non-finite, non-positive, an empty arena).
    """

    def __init__(
        self,
        max_speed_m_s: float,
        arena_min_m: Sequence[float],
        arena_max_m: Sequence[float],
        *,
        position_noise_m: float = 0.01,
        max_stamp_lead_s: float = 0.5,
        bridge_s: float = 0.1,
        replay_window: int = 256,
        quat_norm_tol: float = 1e-2,
    ):
        lo, hi = _floats(arena_min_m, 3), _floats(arena_max_m, 3)
        if lo is None or hi is None or not all(map(math.isfinite, lo + hi)):
            raise ValueError(
                f"arena corners must be 3 finite numbers each, got {arena_min_m!r}, {arena_max_m!r}"
            )
        if not all(a < b for a, b in zip(lo, hi, strict=True)):
            raise ValueError(f"arena_min_m {list(lo)} must be below arena_max_m {list(hi)} on every axis")
        for name, v in (
            ("max_speed_m_s", max_speed_m_s),
            ("max_stamp_lead_s", max_stamp_lead_s),
            ("bridge_s", bridge_s),
            ("quat_norm_tol", quat_norm_tol),
        ):
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        if not (isinstance(position_noise_m, int | float) and math.isfinite(position_noise_m)) or (
            position_noise_m < 0
        ):
            raise ValueError(f"position_noise_m must be a finite number >= 0, got {position_noise_m!r}")
        if isinstance(replay_window, bool) or not isinstance(replay_window, int) or replay_window < 1:
            raise ValueError(f"replay_window must be an int >= 1, got {replay_window!r}")
        self.max_speed_m_s = float(max_speed_m_s)
        self.arena_min_m = lo
        self.arena_max_m = hi
        self.position_noise_m = float(position_noise_m)
        self.max_stamp_lead_s = float(max_stamp_lead_s)
        self.bridge_s = float(bridge_s)
        self.quat_norm_tol = float(quat_norm_tol)
        #: the sentence behind the last refusal ("" after an accepted sample)
        self.detail = ""
        #: refusals by reason code
        self.rejected: dict[str, int] = dict.fromkeys(POSE_REASONS, 0)
        self.accepted = 0
        self._window: deque[tuple[float, ...]] = deque(maxlen=replay_window)
        self._seen: set[tuple[float, ...]] = set()
        self._last: tuple[float, ...] | None = None  # (stamp, x, y, z, qw, qx, qy, qz)
        self._last_recv_s = 0.0
        self._jumped = False

    @property
    def jumped(self) -> bool:
        """A too-fast sample came and no plausible one since: the track may have jumped."""
        return self._jumped

    @property
    def last_stamp_s(self) -> float | None:
        """Stamp of the last accepted sample (None before the first, and after :meth:`reset`)."""
        return None if self._last is None else self._last[0]

    def reset(self) -> None:
        """Forget the track: the next plausible sample starts it again (an explicit re-sync).

        The replay memory is kept, so a reset never lets an old sample back in."""
        self._last = None
        self._jumped = False

    def check(self, stamp_s: float, position_m: Sequence[float], q: Sequence[float], recv_s: float) -> str:
        """Judge one sample; ``""`` when it is accepted (it becomes the reference for the next),
        else a reason code from :data:`POSE_REASONS` (and :attr:`detail` says why). A refused
        sample changes nothing but the counters and the jump latch."""
        why = self._judge(stamp_s, position_m, q, recv_s)
        if why:
            self.rejected[why] += 1
            return why
        self.detail = ""
        return ""

    def _refuse(self, code: str, detail: str) -> str:
        self.detail = detail
        return code

    def _judge(self, stamp_s: float, position_m: Sequence[float], q: Sequence[float], recv_s: float) -> str:
        p, qq = _floats(position_m, 3), _floats(q, 4)
        if p is None or qq is None:
            return self._refuse(REJECT_NON_FINITE, "position needs 3 numbers and q 4")
        try:
            stamp_s, recv_s = float(stamp_s), float(recv_s)
        except (TypeError, ValueError):
            return self._refuse(REJECT_NON_FINITE, "stamp is not a number")
        x, y, z = p
        qw, qx, qy, qz = qq
        if not all_finite((stamp_s, recv_s, x, y, z, qw, qx, qy, qz)):
            return self._refuse(
                REJECT_NON_FINITE, f"non-finite number in stamp {stamp_s!r}, position {p!r} or q {qq!r}"
            )
        norm = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        if abs(norm - 1.0) > self.quat_norm_tol:
            return self._refuse(REJECT_QUATERNION, f"quaternion norm {norm:.6g} is not 1")
        lo, hi = self.arena_min_m, self.arena_max_m
        if not (lo[0] <= x <= hi[0] and lo[1] <= y <= hi[1] and lo[2] <= z <= hi[2]):
            return self._refuse(
                REJECT_OUTSIDE_ARENA,
                f"position {[round(x, 3) for x in p]} m outside the arena {list(lo)} .. {list(hi)} m",
            )
        sample = (stamp_s, *p, *qq)
        last = self._last
        if last is not None and sample == last:
            return self._refuse(REJECT_REPEAT, f"the sample of stamp {stamp_s:.6f} again")
        if sample in self._seen:
            return self._refuse(REJECT_REPLAY, f"a copy of the earlier sample of stamp {stamp_s:.6f}")
        if last is not None:
            dt = stamp_s - last[0]
            if dt == 0.0:
                return self._refuse(REJECT_CONFLICT, f"stamp {stamp_s:.6f} again with another pose")
            if dt < 0.0:
                return self._refuse(
                    REJECT_BACKWARDS, f"stamp {stamp_s:.6f} is {-dt:.6f} s older than {last[0]:.6f}"
                )
            lead = dt - (recv_s - self._last_recv_s)
            if lead > self.max_stamp_lead_s:
                return self._refuse(
                    REJECT_AHEAD,
                    f"stamp advanced {dt:.3f} s in {recv_s - self._last_recv_s:.3f} s of receive time",
                )
            dx, dy, dz = x - last[1], y - last[2], z - last[3]
            dist = math.sqrt(dx * dx + dy * dy + dz * dz)
            if self._jumped and dt > self.bridge_s:
                return self._refuse(
                    REJECT_JUMP,
                    f"no plausible sample for {dt:.3f} s after a too-fast one (now {dist:.3f} m away): "
                    "the track jumped",
                )
            reach = self.max_speed_m_s * dt + self.position_noise_m
            if dist > reach:
                self._jumped = True
                return self._refuse(
                    REJECT_TOO_FAST,
                    f"moved {dist:.3f} m in {dt:.4f} s ({dist / dt:.3g} m/s, "
                    f"limit {self.max_speed_m_s:g} m/s)",
                )
        self._jumped = False
        self._last = sample
        self._last_recv_s = recv_s
        if len(self._window) == self._window.maxlen:
            self._seen.discard(self._window[0])
        self._window.append(sample)
        self._seen.add(sample)
        self.accepted += 1
        return ""


class PeerStateGate:
    """Checks peer :class:`~flightd.io.wire.VehicleState` messages as they arrive on
    ``flightd/<id>/state`` (``key_vehicle_id`` from :func:`flightd.io.wire.vehicle_id_from_key`).

    - the state's ``vehicle_id`` must equal the key's id (:data:`REJECT_ID_MISMATCH`);
    - a state on our own key is our own publication echoed back (:data:`OWN_ECHO`, to ignore)
      only when its stamp is one we published (:meth:`published`); any other is an impostor
      (:data:`REJECT_IMPOSTOR`);
    - each peer's stream passes a :class:`PoseGate` of its own (``gate_kwargs``: its limits), on
      the peer's position, attitude and stamp: a second publisher on one key shows up as
      conflicting or backwards stamps, replays or jumps.
    """

    def __init__(self, own_vehicle_id: int, own_window: int = 64, **gate_kwargs):
        self.own_vehicle_id = int(own_vehicle_id)
        self._gate_kwargs = gate_kwargs
        PoseGate(**gate_kwargs)  # the limits are checked now, not at the first peer
        self._own_stamps: deque[float] = deque(maxlen=own_window)
        self.gates: dict[int, PoseGate] = {}
        self.detail = ""
        self.rejected: dict[str, int] = dict.fromkeys(PEER_REASONS, 0)

    def published(self, stamp_s: float) -> None:
        """Note the ``stamp_s`` of a state we publish, so that its echo is recognised."""
        self._own_stamps.append(float(stamp_s))

    def check(
        self,
        key_vehicle_id: int,
        state_vehicle_id: int,
        stamp_s: float,
        position_m: Sequence[float],
        q: Sequence[float],
        recv_s: float,
    ) -> str:
        """``""`` for a plausible peer state, :data:`OWN_ECHO` for our own, else a reason code."""
        # One frame for the usual peer state (the rules in the order of the class docstring).
        if state_vehicle_id != key_vehicle_id:
            self.detail = (
                f"state of vehicle {state_vehicle_id} published on the key of vehicle {key_vehicle_id}"
            )
            self.rejected[REJECT_ID_MISMATCH] += 1
            return REJECT_ID_MISMATCH
        if key_vehicle_id == self.own_vehicle_id:
            if stamp_s in self._own_stamps:
                self.detail = ""
                self.rejected[OWN_ECHO] += 1
                return OWN_ECHO
            self.detail = (
                f"a state of vehicle {key_vehicle_id} (ours) that we did not publish (stamp {stamp_s!r})"
            )
            self.rejected[REJECT_IMPOSTOR] += 1
            return REJECT_IMPOSTOR
        gate = self.gates.get(key_vehicle_id)
        if gate is None:
            gate = self.gates[key_vehicle_id] = PoseGate(**self._gate_kwargs)
        why = gate.check(stamp_s, position_m, q, recv_s)
        if why:
            self.detail = f"vehicle {key_vehicle_id}: {gate.detail}"
            self.rejected[why] += 1
        else:
            self.detail = ""
        return why
