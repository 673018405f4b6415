"""The planner's thread (:meth:`PlannerLoop.run`): it times itself, takes the peer states and
applies the lost-peer rules under the peer lock, plans in the planning states only, skips the
slot after a step that overran it, and reports a failing step without dying. Real tracks, a
real peer table and (where it plans) the real planner; the control loop's side is a stand-in
that keeps the plans."""

from __future__ import annotations

import itertools
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

from flightd.vehicle import mission as ms
from flightd.vehicle.planner_loop import PlannerLoop, make_planner
from flightd.vehicle.state import MocapTrack, PeerTable
from tests.helpers import offline_vehicle_config, wait_until


def _cfg(tmp_path):
    return offline_vehicle_config(tmp_path / "v.yaml", {"log": {"dir": str(tmp_path / "logs")}})


class _Control:
    """The control loop's side: two real tracks, the plans it is given, a quiet slot."""

    def __init__(self, cfg):
        self.self_track = MocapTrack(cfg.control.velocity_filter_tau_s)
        self.target_track = MocapTrack(cfg.control.velocity_filter_tau_s)
        self.plans = []

    def set_plan(self, plan):
        self.plans.append(plan)

    def quiet_slot_s(self, t_s):
        return t_s

    def feed(self):
        now = time.monotonic()
        self.self_track.update(now, (1.0, 0.0, 1.5), (1.0, 0.0, 0.0, 0.0), now)
        self.target_track.update(now, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), now)


def _loop(cfg, control, planner, leash, state, peers, errors, take=None, lock=None):
    return PlannerLoop(
        cfg,
        planner,
        leash,
        control=control,
        peers=peers,
        mission_state=lambda: state[0],
        error=errors.append,
        log_record=lambda topic, rec: None,
        take_peer_states=take,
        peer_lock=lock,
    )


def _start(loop, stop):
    t = threading.Thread(target=loop.run, args=(stop,), name="flightd-planner", daemon=True)
    t.start()
    return t


def test_plans_on_its_own_thread_in_the_planning_states_only(tmp_path):
    cfg = _cfg(tmp_path)
    control = _Control(cfg)
    peers = PeerTable(cfg.peers, cfg.safety.peer_timeout_s, cfg.safety.peer_forget_s)
    planner, leash = make_planner(cfg)
    assert planner is not None
    state = [ms.READY]
    errors: list[str] = []
    lock = threading.Lock()
    taken = []

    def take():
        taken.append(lock.locked())  # called with the peer lock held

    stop = threading.Event()
    loop = _loop(cfg, control, planner, leash, state, peers, errors, take, lock)
    t = _start(loop, stop)
    try:
        wait_until(lambda: len(taken) >= 3, 10.0, 0.01, "the thread takes the peer states each slot")
        control.feed()
        assert control.plans == []  # not a planning state
        state[0] = ms.TRACK
        wait_until(lambda: (control.feed(), len(control.plans) >= 5)[1], 10.0, 0.01, "plans while tracking")
        p = control.plans[-1]
        assert p.p_d_m.shape == (3,) and np.all(np.isfinite(p.p_d_m)) and loop.plan is p
        stamps = [q.t_s for q in control.plans]
        assert all(b > a for a, b in itertools.pairwise(stamps))
    finally:
        stop.set()
        t.join(5.0)
    assert not t.is_alive()  # the stop wakes its wait at once
    assert taken and all(taken)
    assert errors == []


class _SlowPlanner:
    """Records when each step starts; the first one takes ``first_s``; raises when told to."""

    def __init__(self, first_s):
        self.first_s = first_s
        self.starts = []
        self.fail = False

    def plan(self, own, tgt_p, peers, obstacles_xy=(), target_v_m_s=None, **kw):
        self.starts.append(time.monotonic())
        if self.fail:
            raise RuntimeError("boom")
        if len(self.starts) == 1:
            time.sleep(self.first_s)
        return SimpleNamespace(
            p_d_m=np.array([1.0, 0.0, 1.5]), v_d_m_s=np.zeros(3), h_m=np.zeros(2), yaw_rad=0.0, cost=0.0
        )


def test_a_step_that_overran_its_slot_is_not_followed_at_once(tmp_path):
    cfg = _cfg(tmp_path)
    period = 1.0 / cfg.planner.rate_hz
    control = _Control(cfg)
    control.feed()
    peers = PeerTable(cfg.peers, cfg.safety.peer_timeout_s, cfg.safety.peer_forget_s)
    slow = _SlowPlanner(1.5 * period)
    state = [ms.TRACK]
    errors: list[str] = []
    stop = threading.Event()
    t = _start(_loop(cfg, control, slow, False, state, peers, errors), stop)
    try:
        wait_until(lambda: (control.feed(), len(slow.starts) >= 3)[1], 10.0, 0.01, "three steps")
        # the slot that passed while the first step ran plans nothing: the next step waits for
        # the slot after it
        assert slow.starts[1] - slow.starts[0] >= 2 * period - 1e-3
        slow.fail = True
        n = len(slow.starts)
        wait_until(lambda: len(slow.starts) >= n + 2, 10.0, 0.01, "steps go on after a failure")
    finally:
        stop.set()
        t.join(5.0)
    assert not t.is_alive()
    assert errors and all(e == "planner failed: RuntimeError: boom" for e in errors)


def test_lost_peer_rules_run_on_the_planners_thread(tmp_path):
    cfg = _cfg(tmp_path)
    vid = 2
    control = _Control(cfg)
    peers = PeerTable([vid], cfg.safety.peer_timeout_s, cfg.safety.peer_forget_s)
    peers.update_state(vid, (3.0, 0.0, 1.5), True, ms.TRACK, time.monotonic())
    errors: list[str] = []
    stop = threading.Event()
    t = _start(_loop(cfg, control, None, False, [ms.READY], peers, errors), stop)
    try:
        peers.set_alive(vid, False, time.monotonic())
        wait_until(lambda: any(f"peer {vid} lost" in e for e in errors), 10.0, 0.01, "the peer is lost")
        assert vid in peers.avoided(time.monotonic())
    finally:
        stop.set()
        t.join(5.0)
    assert not t.is_alive()


def test_a_planner_thread_that_dies_says_so(tmp_path):
    cfg = _cfg(tmp_path)

    class _BrokenControl(_Control):
        def quiet_slot_s(self, t_s):
            raise RuntimeError("no slot")

    control = _BrokenControl(cfg)
    peers = PeerTable(cfg.peers, cfg.safety.peer_timeout_s, cfg.safety.peer_forget_s)
    errors: list[str] = []
    state = [ms.READY]
    loop = _loop(cfg, control, None, None, state, peers, errors)
    stop = threading.Event()
    t = _start(loop, stop)
    t.join(10.0)
    stop.set()
    assert not t.is_alive()
    assert errors == ["planner thread died: RuntimeError: no slot"]


def test_plan_once_gives_what_the_planner_gives_for_the_same_inputs(tmp_path):
    """plan_once hands the tracks' floats to the planner as they are: its plan and its
    ``/planner`` record are, bit for bit, those of a second planner (same seed) given the same
    positions as arrays, step after step over random flights."""
    import random

    cfg = _cfg(tmp_path)
    rng = random.Random(3)
    seen_peers = seen_avoided = 0
    for _flight in range(5):
        control = _Control(cfg)
        peers = PeerTable([2, 3, 4], cfg.safety.peer_timeout_s, cfg.safety.peer_forget_s)
        planner, leash = make_planner(cfg)
        reference, _ = make_planner(cfg)
        records = []
        loop = PlannerLoop(
            cfg,
            planner,
            leash,
            control=control,
            peers=peers,
            mission_state=lambda: ms.TRACK,
            error=lambda text: pytest.fail(text),
            log_record=lambda topic, rec, out=records: out.append((topic, rec)),
        )
        t_s = time.monotonic()
        own = [rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(0.5, 2)]
        tgt = [rng.uniform(-1, 1), rng.uniform(-1, 1), 0.0]
        for step in range(40):
            now = t_s + 0.05 * step
            own = [x + rng.uniform(-0.03, 0.03) for x in own]
            tgt = [x + rng.uniform(-0.02, 0.02) for x in tgt]
            control.self_track.update(now, tuple(own), (1.0, 0.0, 0.0, 0.0), now)
            control.target_track.update(now, tuple(tgt), (1.0, 0.0, 0.0, 0.0), now)
            for vid in (2, 3, 4):
                if rng.random() < 0.8 and not (vid == 4 and step > 15):  # 4 goes quiet
                    p = (rng.uniform(-3, 3), rng.uniform(-3, 3), 1.5)
                    peers.update_state(vid, p, rng.random() < 0.9, ms.TRACK, now)
            peers.refresh(now)
            loop.plan_once(now)
            # the planner given what plan_once used to give it: arrays of the same floats
            own_snap, tgt_snap = control.self_track.snapshot, control.target_track.snapshot
            active, avoided = peers.active(now), peers.avoided(now)
            kw = {"own_v_m_s": np.array(own_snap[2])} if leash else {}
            want = reference.plan(
                np.array(own_snap[0]),
                np.array(tgt_snap[0]),
                dict(active),
                obstacles_xy=[p[:2] for p in avoided.values()],
                target_v_m_s=np.array(tgt_snap[2]),
                **kw,
            )
            seen_peers, seen_avoided = max(seen_peers, len(active)), max(seen_avoided, len(avoided))
            got = control.plans[-1]
            assert got.p_d_m.tolist() == want.p_d_m.tolist()
            assert got.v_d_m_s.tolist() == want.v_d_m_s.tolist()
            assert got.step_m.tolist() == want.h_m.tolist() and got.yaw_rad == want.yaw_rad
            topic, rec = records[-1]
            assert topic == "/planner"
            assert rec["p_d_m"] == want.p_d_m.tolist() and rec["v_d_m_s"] == want.v_d_m_s.tolist()
            assert rec["own_m"] == list(own_snap[0]) and rec["cost"] == want.cost
            assert rec["own_v_m_s"] == (list(own_snap[2]) if leash else None)
            assert rec["peers"] == sorted(active) and rec["avoided"] == sorted(avoided)
            assert all(
                type(x) is float for x in (*rec["p_d_m"], *rec["v_d_m_s"], *rec["own_m"], rec["yaw_rad"])
            )
    assert seen_peers == 3 and seen_avoided >= 1  # the flights had peers and lost ones
