"""The planner loop: the PSO surround planner at ``planner.rate_hz``, its reference to the
control loop.

Threads: :meth:`PlannerLoop.run` is the body of the planner's own thread (``flightd-planner``):
it times itself (each step in the quiet slot after a control tick,
:meth:`~flightd.vehicle.control_loop.ControlLoop.quiet_slot_s`), takes the peer states queued
since the last reader and applies the lost-peer rules under the peer table's lock (shared with
the event loop's readers), then plans (:meth:`PlannerLoop.plan_once`). The event loop is not
woken for any of it. The reference reaches the control thread through
:meth:`~flightd.vehicle.control_loop.ControlLoop.set_plan`.
"""

from __future__ import annotations

import contextlib
import logging
import math
import time
from collections.abc import Callable

import numpy as np

from flightd.config import make_planner_params
from flightd.numeric import all_finite
from flightd.vehicle import mission as ms
from flightd.vehicle.control_step import Plan
from flightd.vehicle.outputs import encode_planner, planner_record

log = logging.getLogger("flightd.daemon")

#: mission states in which the planner plans
PLANNING_STATES = (ms.TRACK, ms.TAKEOFF, ms.HOLD)


def make_planner(cfg):
    """``(planner, leash)``: the surround planner of ``cfg`` (None when it cannot be built: the
    vehicle can then take off, hold and land but not track) and whether it plans from its own
    reference leash (with own-velocity lookahead) itself."""
    try:
        from flightd.planning.surround import SurroundPlanner

        params = make_planner_params(cfg)
        planner = SurroundPlanner(params, cfg.vehicle_id)
        step = "compiled" if getattr(planner, "step", "python") == "c" else "Python"
        log.info("vehicle %d: planner step %s", cfg.vehicle_id, step)
        return planner, hasattr(params, "reference_leash_m")
    except Exception as exc:
        log.error("planner unavailable (%s): the vehicle can take off, hold and land but not track", exc)
        return None, False


class PlannerLoop:
    """Plans for one vehicle (see module docstring).

    ``planner``, ``leash``: from :func:`make_planner`; ``control``: the control loop (its
    ``self_track`` and ``target_track`` are read, ``set_plan`` takes the result); ``peers``:
    the peer table; ``mission_state()``: the mission's state; ``error(text)``: report a problem;
    ``log_record(topic, record)``: the flight log; ``take_peer_states()``: applies the peer
    states queued since the last reader (called before each step reads the table);
    ``peer_lock``: held while this thread takes the peer states and applies the lost-peer rules
    (every other thread that applies peer states holds it too); ``log_values(topic, encode,
    values, record)``: the flight log's records that its writer thread encodes
    (:meth:`~flightd.vehicle.outputs.FlightRecorder.log_values`; without it the ``/planner``
    record goes to ``log_record`` as a dict).
    """

    def __init__(
        self,
        cfg,
        planner,
        leash: bool,
        *,
        control,
        peers,
        mission_state: Callable[[], str],
        error: Callable[[str], None],
        log_record: Callable[[str, dict], None],
        take_peer_states: Callable[[], None] | None = None,
        peer_lock=None,
        log_values: Callable[..., None] | None = None,
    ):
        self.cfg = cfg
        self._planner = planner
        self._leash = leash
        self._control = control
        self._peers = peers
        self._mission_state = mission_state
        self._error = error
        self._log = log_record
        self._log_values = log_values
        self._take_peer_states = take_peer_states
        self._peer_lock = peer_lock if peer_lock is not None else contextlib.nullcontext()
        #: the last reference made (the next step may plan from it)
        self.plan: Plan | None = None

    def run(self, stop_event) -> None:
        """Plan until ``stop_event`` (a :class:`threading.Event`) is set (the planner's thread).
        A thread that dies of an unexpected exception is reported (the log and ``error``): the
        control loop then flies on a plan that goes stale, and holds."""
        try:
            self._run(stop_event)
        except BaseException as exc:  # a dead planner must never go unnoticed
            log.critical("planner thread died", exc_info=True)
            with contextlib.suppress(Exception):
                self._error(f"planner thread died: {type(exc).__name__}: {exc}")

    def _run(self, stop_event) -> None:
        period = 1.0 / self.cfg.planner.rate_hz
        # Absolute deadlines: the planner advances the circle by circling_rate * period per step
        # (eq. 23), so a loop that slips a little per step circles slow.
        next_t = time.monotonic()
        overran = False
        while not stop_event.is_set():
            t0 = time.monotonic()
            next_t += period
            if t0 - next_t > period:
                next_t = t0 + period  # fell a whole step behind (a stall): resume, no burst
            try:
                with self._peer_lock:
                    if self._take_peer_states is not None:
                        self._take_peer_states()  # the states that arrived meanwhile, before reading
                    events = self._peers.refresh(t0)
                for ev in events:
                    self._error(ev)
            except Exception as exc:  # the planner's thread must outlive a bad peer state
                log.exception("peer table update failed: %s", exc)
            # A step that ran past the next slot (a stall) is not followed at once by another:
            # that slot plans nothing, as a slot that found the step still running would.
            stepped = not overran and self._mission_state() in PLANNING_STATES
            if stepped:
                try:
                    self.plan_once(t0)
                except Exception as exc:
                    self._error(f"planner failed: {type(exc).__name__}: {exc}")
            # just after a control tick (see ControlLoop.quiet_slot_s): a constant offset from the
            # deadlines, so the steps stay one period apart
            wait_s = self._control.quiet_slot_s(next_t) - time.monotonic()
            overran = stepped and wait_s < 0.0
            if wait_s > 0.0:
                stop_event.wait(wait_s)

    def plan_once(self, now: float) -> None:
        """One planning step at monotonic ``now`` (planner thread)."""
        # One snapshot of each track: the control thread replaces them while this runs on the
        # planner's thread, and position and velocity must come from the same sample.
        own_snap, tgt_snap = self._control.self_track.snapshot, self._control.target_track.snapshot
        if own_snap is None or tgt_snap is None:
            return
        if not self._control.target_track.fresh(now, self.cfg.safety.target_timeout_s):
            return
        # The tracks' plain-float tuples go to the planner as they are: it takes any sequence
        # of floats (an array only costs a conversion there and back).
        tgt_p, tgt_v = tgt_snap[0], tgt_snap[2]
        active = self._peers.active(now)  # a dict of our own, which the planner only reads
        avoided = self._peers.avoided(now)
        obstacles = [p[:2] for p in avoided.values()]
        own = own_snap[0]
        own_from = "measured"
        prev = self.plan
        pc = self.cfg.planner
        if (
            pc.own_position == "reference"
            and not self._leash
            and prev is not None
            and self._mission_state() == ms.TRACK
            and now - prev.t_s <= 3.0 / pc.rate_hz
            and float(np.linalg.norm(prev.p_d_m[:2] - own[:2])) <= pc.reanchor_distance_m
        ):
            # Plan from the last reference, not from the lagging vehicle: with f = |.| the PSO
            # steps are bang-bang, and the vehicle's lag inside that loop makes a radial limit cycle.
            own = (float(prev.p_d_m[0]), float(prev.p_d_m[1]), own[2])
            own_from = "reference"
        t0 = time.perf_counter()
        own_v = own_snap[2] if self._leash else None
        kw = {"own_v_m_s": own_v} if own_v is not None else {}
        out = self._planner.plan(own, tgt_p, active, obstacles_xy=obstacles, target_v_m_s=tgt_v, **kw)
        dt = time.perf_counter() - t0
        p_d = np.asarray(out.p_d_m, dtype=float)
        v_d = np.asarray(out.v_d_m_s, dtype=float)
        yaw = float(out.yaw_rad)
        floats = getattr(out, "floats", None)  # SurroundPlanner's: the arrays' values as floats
        if floats is not None:
            values = floats[0:8]
            p_d_l, v_d_l = values[0:3], values[3:6]
            step = np.array(values[6:8])  # own copy: out's arrays share a buffer
        else:
            step = np.array(out.h_m, dtype=float).reshape(2)
            p_d_l, v_d_l, step_l = p_d.tolist(), v_d.tolist(), step.tolist()
            values = p_d_l + v_d_l + step_l
        values.append(yaw)
        if not all_finite(values):
            self._error("planner produced a non-finite reference: ignored")
            return
        step.setflags(write=False)
        self.plan = Plan(p_d, v_d, yaw, time.monotonic(), step_m=step)
        self._control.set_plan(self.plan)
        # the /planner record (outputs.PLANNER_FIELDS); own_m and own_v_m_s: what the planner
        # was given for itself (it plans from its own reference chain when it has the leash;
        # else the last reference was substituted above). Lists made here and kept by no one.
        values = (
            p_d_l,
            v_d_l,
            yaw,
            float(getattr(out, "cost", math.nan)),
            1 + len(active),
            sorted(active),
            sorted(avoided),
            dt,
            list(own),
            own_from,
            None if own_v is None else list(own_v),
        )
        if self._log_values is not None:
            self._log_values("/planner", encode_planner, values, planner_record)
        else:
            self._log("/planner", planner_record(values))
