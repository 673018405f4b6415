"""Mocap fault detectors for one tracked body: plausibility, jump latch and re-establishment,
frozen poses, latency, and the cross-check against the autopilot's own measurements. Pure: no
I/O, no clock of its own (times are passed in), no configuration file.

Thread: the control thread (the only one that takes mocap samples); one :class:`BodyMonitor`
per body, never shared.

What each detector measures, and what the daemon does with it, is ``docs/mocap-faults.md``.

Frames and units: positions ENU metres, quaternions ``[w, x, y, z]`` FLU→ENU, velocities ENU
m/s; ``stamp_s`` is the mocap host's clock, ``recv_s`` / ``now_s`` the daemon's monotonic clock,
all in seconds.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence

from flightd.geometry import quaternion as quat
from flightd.io import plausibility as pl

#: reason code of an own sample refused because the pose has been frozen in the air
REJECT_FROZEN = "frozen"
#: refusals that may mean the stream itself changed (a re-identified body, a restarted host
#: clock): their samples are tried as a new track (see :class:`BodyMonitor`)
BREAK_REASONS = frozenset({pl.REJECT_JUMP, pl.REJECT_BACKWARDS, pl.REJECT_AHEAD, pl.REJECT_CONFLICT})

#: s, window of the recent-minimum arrival delay (a persistent delay, not one late sample)
LATENCY_WINDOW_S = 0.5
#: s of delay per s: how fast the baseline may rise by itself (the two clocks drift apart; two
#: crystals stay well within 100 ppm of each other)
LATENCY_DRIFT_PER_S = 1e-4


class FrozenDetector:
    """How long a body's pose has been bit-identical (position and attitude, every bit).

    A measured pose always carries noise; the same floats again mean the source repeats its
    last value (a driver holding the pose of a lost body), whatever the stamps say."""

    def __init__(self):
        self._pose: tuple[float, ...] | None = None
        self._since_s = 0.0

    def update(self, position_m: Sequence[float], q: Sequence[float], recv_s: float) -> float:
        """Take an accepted sample; returns the seconds (``recv_s`` clock) the pose has been the
        same (0.0 when it changed)."""
        pose = (*position_m, *q)
        if pose != self._pose:
            self._pose = pose
            self._since_s = recv_s
            return 0.0
        return recv_s - self._since_s

    def reset(self) -> None:
        self._pose = None


class LatencyMonitor:
    """Extra delay of a mocap stream, measured without a synchronised clock.

    ``recv_s - stamp_s`` is the delay plus an unknown clock offset. The baseline is the smallest
    value seen, allowed to rise by itself at ``drift_per_s`` (clock drift); the extra latency is
    the smallest value of the last ``window_s`` minus the baseline. A persistent delay shows in
    full, one late sample not at all. A delay present from the first sample is invisible: that
    needs a synchronised clock (see docs/mocap-faults.md)."""

    def __init__(self, window_s: float = LATENCY_WINDOW_S, drift_per_s: float = LATENCY_DRIFT_PER_S):
        self.window_s = float(window_s)
        self.drift_per_s = float(drift_per_s)
        self.extra_s = 0.0
        self._base: float | None = None
        self._base_at_s = 0.0
        #: (recv_s, offset_s), offsets increasing (a monotonic deque: its head is the minimum)
        self._recent: deque[tuple[float, float]] = deque()

    def update(self, stamp_s: float, recv_s: float) -> float:
        """Take an accepted sample; returns the extra latency (s, >= 0)."""
        off = recv_s - stamp_s
        if self._base is None:
            self._base = off
        else:
            self._base = min(self._base + self.drift_per_s * max(0.0, recv_s - self._base_at_s), off)
        self._base_at_s = recv_s
        r = self._recent
        while r and r[-1][1] >= off:
            r.pop()
        r.append((recv_s, off))
        while r[0][0] < recv_s - self.window_s:
            r.popleft()
        self.extra_s = max(0.0, r[0][1] - self._base)
        return self.extra_s

    def reset(self) -> None:
        self._base = None
        self._recent.clear()
        self.extra_s = 0.0


def tilt_between_deg(q_a: Sequence[float], q_b: Sequence[float]) -> float:
    """Angle (deg) between the body z axes of two attitudes (``[w, x, y, z]``, same world frame):
    the tilt difference, blind to heading (the autopilot's heading may come from a compass)."""
    ax, ay, az = quat.body_z_wxyz(tuple(q_a))
    bx, by, bz = quat.body_z_wxyz(tuple(q_b))
    cx, cy, cz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
    return math.degrees(math.atan2(math.sqrt(cx * cx + cy * cy + cz * cz), ax * bx + ay * by + az * bz))


class CrossCheck:
    """Mocap against what the autopilot measures itself: its attitude (IMU) and its velocity
    estimate. A disagreement beyond ``tilt_deg`` or ``velocity_m_s`` sustained for ``sustain_s``
    is a fault. Missing telemetry (None) is not judged and clears the timer."""

    def __init__(self, tilt_deg: float, velocity_m_s: float, sustain_s: float):
        self.tilt_deg = float(tilt_deg)
        self.velocity_m_s = float(velocity_m_s)
        self.sustain_s = float(sustain_s)
        self.detail = ""
        self._since_s: float | None = None

    def update(self, now_s: float, q_mocap, v_mocap, q_autopilot=None, v_autopilot=None) -> str:
        """Returns the fault (a sentence) once the disagreement has lasted ``sustain_s``, else ""."""
        why = []
        if q_autopilot is not None:
            tilt = tilt_between_deg(q_mocap, q_autopilot)
            if not tilt <= self.tilt_deg:
                why.append(f"tilt {tilt:.1f} deg apart (limit {self.tilt_deg:g})")
        if v_autopilot is not None:
            dv = math.dist(v_mocap, v_autopilot)
            if not dv <= self.velocity_m_s:
                why.append(f"velocity {dv:.2f} m/s apart (limit {self.velocity_m_s:g})")
        if not why:
            self._since_s = None
            self.detail = ""
            return ""
        if self._since_s is None:
            self._since_s = now_s
        lasted = now_s - self._since_s
        self.detail = f"mocap disagrees with the autopilot for {lasted:.2f} s: " + ", ".join(why)
        return self.detail if lasted >= self.sustain_s else ""

    def reset(self) -> None:
        self._since_s = None
        self.detail = ""


class BodyMonitor:
    """The plausibility gate of one body plus its fault detectors.

    ``gate_kwargs``: the :class:`~flightd.io.plausibility.PoseGate` limits. ``frozen_s``: a pose
    bit-identical this long is frozen (None: not judged, e.g. the target, which software may
    publish as a fixed pose). ``reset_stable_s``: how long refused samples must form a
    consistent track of their own before it may replace the old one.

    :meth:`admit` judges each sample. The gate's refusals are final for the sample; those in
    :data:`BREAK_REASONS` are also fed to a *candidate* gate of their own: when the stream
    jumped (a re-identified body) or its clock restarted, the candidate follows the new track,
    and :meth:`candidate_stable_s` says for how long it has been consistent. Nothing switches
    to it by itself: the caller decides (:meth:`reestablish`).
    """

    def __init__(self, gate_kwargs: dict, *, frozen_s: float | None, reset_stable_s: float):
        self._gate_kwargs = dict(gate_kwargs)
        self.gate = pl.PoseGate(**self._gate_kwargs)
        self.frozen_s = frozen_s
        self.reset_stable_s = float(reset_stable_s)
        self.frozen = FrozenDetector()
        self.latency = LatencyMonitor()
        #: seconds the pose has been bit-identical (at the last accepted sample)
        self.frozen_for_s = 0.0
        #: why the last sample was refused, as a sentence ("" after an accepted one)
        self.detail = ""
        #: the first refusal of the current break (a sentence), "" while the stream is whole
        self.break_detail = ""
        #: position (ENU m) of the last refused sample, None before any
        self.refused_position_m: tuple[float, ...] | None = None
        self._cand: pl.PoseGate | None = None
        self._cand_since_s = 0.0
        self._cand_last_s = 0.0

    @property
    def broken(self) -> bool:
        """The gate refuses the stream as it is now (a jump latched, or a break pending)."""
        return bool(self.break_detail)

    @property
    def jump_latched(self) -> bool:
        return self.gate.jumped and bool(self.break_detail)

    def admit(self, stamp_s: float, position_m, q, recv_s: float, *, airborne: bool = False) -> str:
        """Judge one decoded sample: ``""`` to take it into the track, else a reason code (a
        :data:`~flightd.io.plausibility.POSE_REASONS` one, or :data:`REJECT_FROZEN` for a pose
        frozen for ``frozen_s`` while ``airborne``)."""
        code = self.gate.check(stamp_s, position_m, q, recv_s)
        if code:
            self.detail = self.gate.detail
            try:
                self.refused_position_m = tuple(float(x) for x in position_m)
            except (TypeError, ValueError):
                self.refused_position_m = None
            if code in BREAK_REASONS:
                if code == pl.REJECT_JUMP or self.break_detail:
                    self.break_detail = self.break_detail or self.gate.detail
                self._feed_candidate(stamp_s, position_m, q, recv_s)
            return code
        self.break_detail = ""
        self._cand = None
        self.detail = ""
        self.latency.update(float(stamp_s), float(recv_s))
        if self.frozen_s is not None:
            self.frozen_for_s = self.frozen.update(position_m, q, recv_s)
            if airborne and self.frozen_for_s >= self.frozen_s:
                self.detail = (
                    f"pose bit-identical for {self.frozen_for_s:.2f} s with fresh stamps "
                    f"(limit {self.frozen_s:g} s)"
                )
                return REJECT_FROZEN
        return ""

    def _feed_candidate(self, stamp_s, position_m, q, recv_s) -> None:
        c = self._cand
        if c is None or c.check(stamp_s, position_m, q, recv_s) not in ("", pl.REJECT_REPEAT):
            # the refused samples do not follow the candidate either: start it again from this one
            self._cand = pl.PoseGate(**self._gate_kwargs)
            self._cand.check(stamp_s, position_m, q, recv_s)
            self._cand_since_s = recv_s
        self._cand_last_s = recv_s
        if not self.break_detail and recv_s - self._cand_since_s > self.gate.bridge_s:
            # refused for longer than a spike may last, and consistent among themselves: a break
            self.break_detail = self.detail

    def candidate_stable_s(self, now_s: float) -> float:
        """How long (s) the refused samples have formed one consistent track (0 without a break,
        and once they stopped coming for more than ``reset_stable_s``)."""
        if self._cand is None or not self.break_detail or now_s - self._cand_last_s > self.reset_stable_s:
            return 0.0
        return self._cand_last_s - self._cand_since_s

    def reestablish(self) -> str:
        """Drop the old track: the next plausible sample starts a new one (the caller restarts its
        track too). Returns the break it ends (a sentence)."""
        why = self.break_detail
        self.gate.reset()
        self.frozen.reset()
        self.latency.reset()
        self.frozen_for_s = 0.0
        self.break_detail = ""
        self._cand = None
        return why

    def counts(self) -> dict[str, int]:
        """Refusals by reason code (non-zero only)."""
        return {k: v for k, v in self.gate.rejected.items() if v}
