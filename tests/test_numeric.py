"""flightd.numeric.all_finite: the one finite check the decoders, the gates and the setpoint path share."""

import math

from hypothesis import given
from hypothesis import strategies as st

from flightd.numeric import all_finite


def test_a_finite_sum_that_overflows_is_still_all_finite():
    assert not math.isfinite(sum((1e308, 1e308)))
    assert all_finite((1e308, 1e308))


def test_nan_and_infinities_anywhere_are_not_finite():
    for bad in (math.nan, math.inf, -math.inf):
        for i in range(3):
            v = [0.0, 1.0, 2.0]
            v[i] = bad
            assert not all_finite(v)
    assert not all_finite((math.inf, -math.inf))  # a sum of NaN, not zero


@given(st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=8))
def test_the_same_answer_as_checking_every_element(values):
    assert all_finite(values) == all(math.isfinite(x) for x in values)
