"""Simulated motion capture: every body's pose as a ROS 2 ``geometry_msgs/msg/PoseStamped``
(CDR, :mod:`flightd.io.cdr`), ENU world / FLU body, one Zenoh key per body.

Frames are taken at ``rate_hz`` on the simulation clock. Each frame of each body may be
dropped (``drop_fraction``, seeded RNG) or suppressed by a scripted freeze window (the tracker
loses the body: nothing is published for it); position noise is Gaussian per axis
(``position_noise_std_m``), attitude noise a Gaussian rotation vector (``attitude_noise_std_rad``
per axis) applied in the body frame. The header stamp is the capture time (``epoch_s + t_s``,
so in real time it is Unix time, as a ROS driver stamps it); the sample is published
``latency_s`` later, plus a per-frame jitter drawn uniformly from ``[0, latency_jitter_s)``
(every body of a frame shares it: a frame travels as one packet; the draws come from their own
seeded stream, so noise and drops do not change with it).

Scheduled faults (``mocap.faults``, :class:`sim.config.MocapFault`) act on their body's frames
while active: a frozen pose (fresh stamps, or the whole sample repeated), a jump or a one-frame
spike of ``offset_m``, extra latency, random frame loss, or total loss. Each is counted in
``counters`` under ``fault_<kind>``.

No Zenoh here: the world passes a ``publish(key, payload)`` callable. Runs on the simulator's
loop thread (:meth:`MocapSystem.tick` from the world's step).
"""

from __future__ import annotations

import heapq
import itertools
import math
from collections.abc import Callable

import numpy as np

from flightd.geometry import quaternion as quat
from flightd.io.cdr import encode_raw, split_stamp
from sim.config import MocapConfig


class MocapSystem:
    """Samples body poses and publishes them with noise, dropouts, freezes and latency.

    ``counters``: frames taken, samples published, dropped (random), frozen (scripted), errors.
    """

    def __init__(
        self,
        cfg: MocapConfig,
        publish: Callable[[str, bytes], object],
        *,
        seed: int = 0,
        epoch_s: float = 0.0,
    ):
        self.cfg = cfg
        self.publish = publish
        self.epoch_s = float(epoch_s)
        self.period_s = 1.0 / cfg.rate_hz
        self._rng = np.random.default_rng(seed)
        self._jitter_rng = np.random.default_rng([seed, 1])
        self._next_jitter_s = self._draw_jitter()
        self._frame = 0
        self._queue: list[tuple[float, int, str, bytes]] = []
        self._seq = itertools.count()
        self._keys: dict[str, str] = {}
        self.counters = {"frames": 0, "published": 0, "dropped": 0, "frozen": 0, "errors": 0}
        for f in cfg.faults:
            self.counters[f"fault_{f.kind}"] = 0
        #: per (fault index, body): the pose (freeze) or payload (freeze_stamp) taken at its start,
        #: or True once a spike was sent
        self._fault_memory: dict[tuple[int, str], object] = {}

    def _draw_jitter(self) -> float:
        j = self.cfg.latency_jitter_s
        return float(self._jitter_rng.uniform(0.0, j)) if j > 0 else 0.0

    def key(self, body: str) -> str:
        k = self._keys.get(body)
        if k is None:
            k = self._keys[body] = self.cfg.key_for(body)
        return k

    def frozen(self, body: str, t_s: float) -> bool:
        for f in self.cfg.freezes:
            if (f.body is None or f.body == body) and f.t_s <= t_s < f.t_s + f.duration_s:
                return True
        return False

    def due(self, t_s: float) -> bool:
        """True when a frame is due at sim time ``t_s`` (frame n is due at n / rate_hz)."""
        return t_s + 1e-9 >= self._frame * self.period_s

    def output_due(self, t_s: float) -> bool:
        """True when a tick at sim time ``t_s`` would publish (a frame, or a delayed sample)."""
        # the next frame's jitter is drawn ahead, so this stays exact with jitter too
        lat = self.cfg.latency_s + self._next_jitter_s
        if lat <= 0:
            return self.due(t_s)
        return bool(self._queue and self._queue[0][0] <= t_s + 1e-9) or self.due(t_s - lat)

    def tick(self, t_s: float, poses: Callable[[], dict[str, tuple[np.ndarray, np.ndarray]]]) -> None:
        """Take a frame if one is due (``poses()`` → ``{body: (p_m (3,), q (4,))}``, ENU/FLU),
        then publish every queued sample whose latency has elapsed."""
        if self.due(t_s):
            # frames are counted on the clock, so a late tick takes one frame, not a burst
            self._frame = math.floor(t_s / self.period_s + 1e-9) + 1
            self.counters["frames"] += 1
            self._take(t_s, poses())
        self._release(t_s)

    def _take(self, t_s: float, poses: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
        c = self.cfg
        latency_s = c.latency_s + self._next_jitter_s
        self._next_jitter_s = self._draw_jitter()
        for body, (p, q) in poses.items():
            if self.frozen(body, t_s):
                self.counters["frozen"] += 1
                continue
            faults = (
                [(j, f) for j, f in enumerate(c.faults) if f.body is None or f.body == body]
                if c.faults
                else ()
            )
            active = [(j, f) for j, f in faults if f.active(t_s)]
            for j, f in faults:
                if not f.active(t_s) and f.kind in ("freeze", "freeze_stamp"):
                    self._fault_memory.pop((j, body), None)  # a later window takes a new pose
            if active and any(f.kind == "loss" for _, f in active):
                self.counters["fault_loss"] += 1
                continue
            if active and any(f.kind == "drop" and self._rng.random() < f.fraction for _, f in active):
                self.counters["fault_drop"] += 1
                continue
            if c.drop_fraction > 0 and self._rng.random() < c.drop_fraction:
                self.counters["dropped"] += 1
                continue
            for j, f in active:
                if f.kind == "jump":
                    p = p + f.offset_m
                    self.counters["fault_jump"] += 1
                elif f.kind == "spike" and (j, body) not in self._fault_memory:
                    self._fault_memory[(j, body)] = True
                    p = p + f.offset_m
                    self.counters["fault_spike"] += 1
            if c.position_noise_std_m > 0:
                p = p + self._rng.normal(0.0, c.position_noise_std_m, 3)
            if c.attitude_noise_std_rad > 0:
                rv = self._rng.normal(0.0, c.attitude_noise_std_rad, 3)
                q = quat.normalize(quat.multiply(q, quat.exp(0.5 * rv)))
            # plain floats: tolist() gives the same values as float() of each element, faster
            w, x, y, z = q.tolist() if isinstance(q, np.ndarray) else (float(v) for v in q)
            if w < 0.0:
                w, x, y, z = -w, -x, -y, -z
            px, py, pz = p.tolist() if isinstance(p, np.ndarray) else (float(v) for v in p)
            fin = math.isfinite
            if not (fin(w) and fin(x) and fin(y) and fin(z) and fin(px) and fin(py) and fin(pz)):
                self.counters["errors"] += 1
                continue
            for j, f in active:
                if f.kind == "freeze":
                    # the same floats, every bit, with the stamp of each new frame
                    px, py, pz, w, x, y, z = self._fault_memory.setdefault(
                        (j, body), (px, py, pz, w, x, y, z)
                    )
                    self.counters["fault_freeze"] += 1
            try:
                # encode_raw: the PoseStamped layout without building a Pose (this runs ~500/s)
                sec, nanosec = split_stamp(self.epoch_s + t_s)
                payload = encode_raw(sec, nanosec, c.frame_id, (px, py, pz), (x, y, z, w))
            except ValueError:
                self.counters["errors"] += 1
                continue
            for j, f in active:
                if f.kind == "freeze_stamp":
                    payload = self._fault_memory.setdefault((j, body), payload)
                    self.counters["fault_freeze_stamp"] += 1
            delay_s = latency_s
            if active:
                delay_s = latency_s + sum(f.latency_s for _, f in active if f.kind == "latency")
                if any(f.kind == "latency" for _, f in active):
                    self.counters["fault_latency"] += 1
            if delay_s <= 0:
                self._out(self.key(body), payload)
            else:
                heapq.heappush(self._queue, (t_s + delay_s, next(self._seq), self.key(body), payload))

    def _release(self, t_s: float) -> None:
        q = self._queue
        while q and q[0][0] <= t_s + 1e-9:
            _, _, key, payload = heapq.heappop(q)
            self._out(key, payload)

    def _out(self, key: str, payload: bytes) -> None:
        ok = self.publish(key, payload)
        if ok is False:
            self.counters["errors"] += 1
        else:
            self.counters["published"] += 1
