"""The peer rules written in fewer steps decide exactly as their plain forms (kept here as the
reference, in the form they had before): :meth:`PeerTable.refresh`, ``active`` and ``avoided``,
:meth:`PeerStateGate.check` and the planner's ``_xy``, over random sequences of inputs. Pure.
"""

from __future__ import annotations

import math
import random

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightd.io import plausibility as pl
from flightd.planning import surround
from flightd.vehicle.state import PeerTable

# ---------------------------------------------------------------------------------------------
# the reference forms


class PlainPeerTable(PeerTable):
    """:class:`PeerTable` with the lost-peer rules calling ``_is_active`` per peer."""

    def refresh(self, now_s):
        events = []
        for info in self.peers.values():
            active = self._is_active(info, now_s)
            if active:
                if info.lost_since_s is not None:
                    events.append(f"peer {info.vehicle_id} back in the formation")
                info.lost_since_s = None
                info.lost_reason = ""
                continue
            if info.lost_since_s is not None and self._state_fresh(info, now_s) and not info.in_air:
                events.append(f"peer {info.vehicle_id} seen on the ground: no longer avoided")
                info.lost_since_s = None
                info.lost_reason = ""
                continue
            if (
                info.lost_since_s is None
                and info.position_m is not None
                and info.state_received_s is not None
            ):
                if info.in_air and (info.alive is False or not self._state_fresh(info, now_s)):
                    info.lost_since_s = now_s
                    info.lost_reason = "liveliness gone" if info.alive is False else "state stale"
                    events.append(
                        f"peer {info.vehicle_id} lost ({info.lost_reason}): dropped from the planner, "
                        "avoiding its last known position"
                    )
        return events

    def active(self, now_s):
        return {v: i.position_m for v, i in self.peers.items() if self._is_active(i, now_s)}

    def update_state(self, vehicle_id, position_m, in_air, mission_state, now_s):
        info = self.peers.get(int(vehicle_id))
        if info is None:
            return False
        p = np.array(position_m, dtype=float)  # our own copy
        if p.shape != (3,):
            return False
        x, y, z = p.tolist()
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            return False
        info.position_m = p
        info.in_air = bool(in_air)
        info.mission_state = mission_state
        info.state_received_s = now_s
        return True

    def avoided(self, now_s):
        out = {}
        for v, i in self.peers.items():
            if i.lost_since_s is None or i.position_m is None:
                continue
            seen_on_ground = self._state_fresh(i, now_s) and not i.in_air
            if seen_on_ground or now_s - i.lost_since_s > self.forget_s:
                continue
            out[v] = i.position_m
        return out


class PlainPeerStateGate(pl.PeerStateGate):
    """:class:`PeerStateGate` judging in a frame of its own."""

    def check(self, key_vehicle_id, state_vehicle_id, stamp_s, position_m, q, recv_s):
        why = self._plain_judge(key_vehicle_id, state_vehicle_id, stamp_s, position_m, q, recv_s)
        if why:
            self.rejected[why] += 1
        else:
            self.detail = ""
        return why

    def _plain_judge(self, key_vid, state_vid, stamp_s, position_m, q, recv_s):
        if state_vid != key_vid:
            self.detail = f"state of vehicle {state_vid} published on the key of vehicle {key_vid}"
            return pl.REJECT_ID_MISMATCH
        if key_vid == self.own_vehicle_id:
            if stamp_s in self._own_stamps:
                self.detail = ""
                return pl.OWN_ECHO
            self.detail = f"a state of vehicle {key_vid} (ours) that we did not publish (stamp {stamp_s!r})"
            return pl.REJECT_IMPOSTOR
        gate = self.gates.get(key_vid)
        if gate is None:
            gate = self.gates[key_vid] = pl.PoseGate(**self._gate_kwargs)
        why = gate.check(stamp_s, position_m, q, recv_s)
        if why:
            self.detail = f"vehicle {key_vid}: {gate.detail}"
        return why


def plain_xy(value, what):
    if type(value) is np.ndarray:
        value = value.tolist() if value.ndim == 1 else value.reshape(-1).tolist()
    try:
        n = len(value)
    except TypeError as exc:
        raise ValueError(f"{what} is not a numeric position: {value!r}") from exc
    if n not in (2, 3):
        raise ValueError(f"{what} must have 2 or 3 components (x, y[, z]), got {n}")
    try:
        x, y = float(value[0]), float(value[1])
        z = float(value[2]) if n == 3 else 0.0
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} is not a numeric position: {value!r}") from exc
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        raise ValueError(f"{what} is not finite: {[x, y, z][:n]}")
    return complex(x, y)


# ---------------------------------------------------------------------------------------------
# the tables


def _table_state(t: PeerTable) -> list:
    return [
        (v, None if i.position_m is None else i.position_m.tolist(), i.in_air, i.mission_state,
         i.state_received_s, i.alive, i.alive_changed_s, i.lost_since_s, i.lost_reason)
        for v, i in t.peers.items()
    ]  # fmt: skip


def _views(t: PeerTable, now_s: float) -> tuple:
    a, b = t.active(now_s), t.avoided(now_s)
    return (
        {v: p.tolist() for v, p in a.items()},
        {v: p.tolist() for v, p in b.items()},
        t.summary(now_s),
    )


def _odd_position(rng, p):
    """``p`` as another kind of position: a tuple, an array, ints, NumPy or subclassed floats, a
    wrong length, nested, a text, or an overflowing value."""

    class F(float):
        pass

    return rng.choice(
        (
            tuple(p),
            np.array(p),
            np.array(p, dtype=np.float32),
            [np.float64(x) for x in p],
            [F(x) for x in p],
            [int(x) if math.isfinite(x) else 0 for x in p],
            [True, 0.0, 1.0],
            p[:2],
            [*p, 0.0],
            [p],
            "abc",
            ["1.0", "2.0", "3.0"],
            [1e308, 1e308, 1e308],
            None,
        )
    )


def _outcome(fn, args):
    try:
        return ("ok", fn(*args))
    except Exception as exc:
        return ("error", type(exc).__name__, str(exc))


@pytest.mark.parametrize("seed", range(30))
def test_peer_table_rules_as_before(seed):
    rng = random.Random(seed)
    ids = [2, 3, 4, 7]
    fast, plain = PeerTable(ids, 0.5, 3.0), PlainPeerTable(ids, 0.5, 3.0)
    now = 0.0
    for _ in range(400):
        now += rng.choice((0.01, 0.05, 0.2, 0.6, 1.5, 4.0))
        op = rng.random()
        vid = rng.choice([*ids, 9])
        if op < 0.45:
            p = [rng.uniform(-3, 3), rng.uniform(-3, 3), rng.choice((0.0, 1.5))]
            if rng.random() < 0.05:
                p[rng.randrange(3)] = rng.choice((math.nan, math.inf))
            if rng.random() < 0.2:  # every other kind of position: the plain form's answer too
                p = _odd_position(rng, p)
            if rng.random() < 0.05:
                vid = rng.choice((True, float(vid), np.int64(vid)))
            args = (vid, p, rng.random() < 0.8, rng.choice(("track", "landed")), now)
            assert _outcome(fast.update_state, args) == _outcome(plain.update_state, args)
        elif op < 0.6:
            alive = rng.random() < 0.6
            assert fast.set_alive(vid, alive, now) == plain.set_alive(vid, alive, now)
        elif op < 0.9:
            assert fast.refresh(now) == plain.refresh(now)
        assert _views(fast, now) == _views(plain, now)
        assert _table_state(fast) == _table_state(plain)


# ---------------------------------------------------------------------------------------------
# the peer gate

GATE = dict(max_speed_m_s=5.0, arena_min_m=(-10, -10, -1), arena_max_m=(10, 10, 8), replay_window=16)


@pytest.mark.parametrize("seed", range(20))
def test_peer_state_gate_as_before(seed):
    rng = random.Random(seed)
    fast, plain = pl.PeerStateGate(1, own_window=8, **GATE), PlainPeerStateGate(1, own_window=8, **GATE)
    stamps = {v: 100.0 for v in (1, 2, 3)}
    pos = {v: [0.0, float(v), 1.0] for v in (1, 2, 3)}
    recv = 0.0
    history = []
    for _ in range(500):
        recv += 0.04
        key = rng.choice((1, 2, 2, 3, 3))
        state = key if rng.random() < 0.9 else rng.choice((1, 2, 3, 4))
        kind = rng.random()
        if kind < 0.6:
            stamps[key] += 0.04
            pos[key] = [x + rng.uniform(-0.1, 0.1) for x in pos[key]]
        elif kind < 0.7:
            pos[key] = [x + rng.uniform(-3, 3) for x in pos[key]]  # a jump
        elif kind < 0.8:
            stamps[key] -= rng.choice((0.0, 0.04))  # the same or an older stamp
        elif kind < 0.85 and history:
            key, state, stamp, p = rng.choice(history)  # a replay
            stamps[key], pos[key] = stamp, list(p)
        if key == 1 and rng.random() < 0.5:
            for g in (fast, plain):
                g.published(stamps[1])
        q = rng.choice(([1.0, 0.0, 0.0, 0.0], [0.9, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]))
        p = list(pos[key])
        if rng.random() < 0.03:
            p[0] = math.nan
        args = (key, state, stamps[key], p, q, recv)
        assert fast.check(*args) == plain.check(*args)
        assert fast.detail == plain.detail and fast.rejected == plain.rejected
        assert {v: (g.accepted, g.rejected, g.jumped) for v, g in fast.gates.items()} == {
            v: (g.accepted, g.rejected, g.jumped) for v, g in plain.gates.items()
        }
        if rng.random() < 0.05 and key in fast.gates:
            fast.gates[key].reset()
            plain.gates[key].reset()
        history.append((key, state, stamps[key], tuple(p)))


# ---------------------------------------------------------------------------------------------
# the planner's positions

component = st.one_of(
    st.floats(),
    st.sampled_from([0.0, -0.0, math.nan, math.inf, -math.inf, 1.7976931348623157e308, 5e-324]),
    st.integers(-(10**400), 10**400),
    st.booleans(),
    st.floats(allow_nan=False).map(np.float64),
    st.just("1.5"),
    st.none(),
)
positions = st.one_of(
    st.lists(component, min_size=0, max_size=4),
    st.lists(component, min_size=0, max_size=4).map(tuple),
    st.lists(st.floats(), min_size=1, max_size=4).map(np.array),
    st.just(3.0),
)


def _xy_outcome(fn, value):
    try:
        z = fn(value, "own position")
    except Exception as e:  # the plain form lets an OverflowError through: so must the other
        return ("error", type(e).__name__, str(e))
    assert type(z) is complex
    return ("ok", z.real.hex(), z.imag.hex())


@settings(max_examples=500, deadline=None)
@given(positions)
def test_xy_as_before(value):
    assert _xy_outcome(surround._xy, value) == _xy_outcome(plain_xy, value)
