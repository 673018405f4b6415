"""The ``/planner`` record: the writer thread's direct encoding gives the very bytes the generic
JSON path gives, for every kind of value a planning step may carry, and the planner loop's
record reaches the flight log through the writer's queue."""

from __future__ import annotations

import math
import random

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from flightd.io.flightlog import encode_json, read_messages
from flightd.vehicle.outputs import FlightRecorder, encode_planner, planner_record


def _values(rng: random.Random, own_v=True):
    f = lambda: rng.uniform(-50, 50) * 10 ** rng.randint(-9, 2)  # noqa: E731
    ids = sorted(rng.sample(range(1, 255), rng.randint(0, 5)))
    return (
        [f(), f(), 1.5],
        [f(), f(), 0.0],
        f(),
        abs(f()),
        1 + len(ids),
        ids,
        sorted(rng.sample(range(1, 255), rng.randint(0, 2))),
        rng.random() * 1e-3,
        [f(), f(), f()],
        rng.choice(["measured", "reference"]),
        [f(), f(), f()] if own_v else None,
    )


def test_same_bytes_as_the_generic_path_for_usual_steps():
    rng = random.Random(11)
    for i in range(3000):
        v = _values(rng, own_v=i % 3 != 0)
        assert encode_planner(v) == encode_json(planner_record(v))


_ODD = st.one_of(
    st.floats(),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.booleans(),
    st.none(),
    st.text(max_size=5),
    st.builds(np.float64, st.floats(allow_nan=False)),
    st.builds(np.int64, st.integers(min_value=-(2**63), max_value=2**63 - 1)),
    st.lists(st.floats(), max_size=4),
    st.lists(st.integers(min_value=-3, max_value=300), max_size=4),
)


@settings(max_examples=600, deadline=None)
@given(st.lists(st.tuples(st.integers(min_value=0, max_value=10), _ODD), max_size=3), st.integers(0, 2**32))
def test_same_bytes_or_same_error_for_any_value(changes, seed):
    v = list(_values(random.Random(seed), own_v=seed % 2 == 0))
    for k, x in changes:
        v[k] = x
    v = tuple(v)
    try:
        want = encode_json(planner_record(v))
    except (TypeError, ValueError) as e:
        try:
            encode_planner(v)
        except type(e):
            return
        raise AssertionError(f"encode_planner accepted what encode_json refuses: {v!r}") from None
    assert encode_planner(v) == want


def test_non_finite_cost_is_null_as_on_the_generic_path():
    v = list(_values(random.Random(1)))
    v[3] = math.nan
    assert b'"cost":null' in encode_planner(tuple(v))


def test_recorder_queues_values_for_the_writer(tmp_path):
    from tests.helpers import offline_vehicle_config

    cfg = offline_vehicle_config(tmp_path / "v.yaml", {"log": {"dir": str(tmp_path / "logs")}})
    rec = FlightRecorder(cfg)
    rec.open()
    rng = random.Random(5)
    sent = [_values(rng) for _ in range(50)]
    for v in sent:
        rec.log_values("/planner", encode_planner, v, planner_record)
    fl = rec._log
    assert fl is not None and len(fl._queue) + fl.written == 50  # queued as values, not encoded here
    rec.close({"ticks": 0})
    (path,) = (tmp_path / "logs").glob("*.mcap")
    got = [m for topic, _, m in read_messages(path) if topic == "/planner"]
    assert got == [planner_record(v) for v in sent]


class _OldKindOfWriter:
    """A flight log without ``log_values`` (the recorder's factory may make any writer)."""

    def __init__(self, path):
        self.records = []

    def log(self, topic, t_ns, msg):
        self.records.append((topic, msg))
        return True

    def close(self):
        pass


def test_recorder_encodes_itself_for_a_writer_without_log_values(tmp_path):
    from tests.helpers import offline_vehicle_config

    cfg = offline_vehicle_config(tmp_path / "v.yaml", {"log": {"dir": str(tmp_path / "logs")}})
    rec = FlightRecorder(cfg, factory=_OldKindOfWriter)
    rec.open()
    v = _values(random.Random(2))
    rec.log_values("/planner", encode_planner, v, planner_record)
    assert rec._log.records == [("/planner", planner_record(v))]
