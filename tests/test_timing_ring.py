"""The compiled ring store (``_step_c.Ring`` under timing.CRing) against timing.PyRing.

Random appends (floats of every kind, ints, bools, NumPy floats) to rings of random sizes,
before and after they wrap: the same length and the same values, by their bits, at every step;
the summaries of two Timings, one per store, the same. Skipped where the extension is not built.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightd.vehicle import timing

pytestmark = pytest.mark.skipif(timing.CRing is None, reason="flightd/vehicle/_step_c.c is not built")

values = st.one_of(
    st.floats(),
    st.floats(-1.0, 1.0),
    st.integers(-(2**53), 2**53),
    st.booleans(),
    st.floats(allow_nan=False).map(np.float64),
    st.sampled_from([math.nan, -math.nan, math.inf, -math.inf, -0.0, 5e-324, None, "2.5", 2**70]),
    st.floats(width=32).map(np.float32),
    st.integers(-100, 100).map(np.int64),
)


def same(a: np.ndarray, b: np.ndarray) -> bool:
    return a.dtype == b.dtype == np.float64 and a.shape == b.shape and a.tobytes() == b.tobytes()


@settings(max_examples=400, deadline=None)
@given(n=st.integers(1, 12), vals=st.lists(values, max_size=60))
def test_the_compiled_ring_is_the_pure_ring(n, vals):
    c, p = timing.CRing(n), timing.PyRing(n)
    assert len(c) == len(p) == 0 and same(c.values(), p.values())
    for v in vals:
        c.append(v)
        p.append(v)
        assert len(c) == len(p)
        assert same(c.values(), p.values())
    assert c.count == len(vals) and c.n == n


def test_a_copy_stays_as_it_was_taken():
    r = timing.CRing(3)
    for v in (1.0, 2.0):
        r.append(v)
    got = r.values()
    r.append(3.0)
    r.append(4.0)
    assert got.tolist() == [1.0, 2.0] and r.values().tolist() == [2.0, 3.0, 4.0]
    with pytest.raises((TypeError, BufferError)):
        memoryview(r).cast("B")[0:1] = b"x"  # nobody writes the store but append
    assert r.values().tolist() == [2.0, 3.0, 4.0]


def test_refusals_leave_the_ring_as_it_was():
    for cls in (timing.CRing, timing.PyRing):
        with pytest.raises(ValueError):
            cls(0)
        r = cls(2)
        r.append(1.0)
        with pytest.raises(ValueError):
            r.append("x")
        with pytest.raises(OverflowError):
            r.append(10**400)
        with pytest.raises(TypeError):
            r.append(object())
        assert len(r) == 1 and r.values().tolist() == [1.0]


def test_summaries_of_both_stores_agree(monkeypatch):
    out = []
    for cls in (timing.CRing, timing.PyRing):
        monkeypatch.setattr(timing, "Ring", cls)
        t = timing.Timing(n=500)
        assert isinstance(t.periods_s, cls)
        r = np.random.default_rng(3)
        for _ in range(700):
            t.periods_s.append(0.01 + 1e-4 * r.standard_normal())
            t.compute_s.append(2e-5 * r.random())
            t.latencies_s.append(1e-3 * r.random())
            t.data_age_s.append(2e-3 * r.random())
            t.mocap_offsets_s.append(1e-3 * r.random())
        out.append(t.summary(0.01))
    a, b = out
    assert a.keys() == b.keys()
    for k in a:
        assert np.float64(a[k]).tobytes() == np.float64(b[k]).tobytes(), k
