"""The interval kernel is sound: every operation's enclosure contains the exact rational
result, for every choice of reals in the operand enclosures, on random and adversarial
operands (subnormals, huge magnitudes, signed zeros, ties, infinite bounds); and the
scalar :class:`Interval` is the kernel on a batch of one."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cageverify.analysis import interval as K

SETTINGS = settings(max_examples=200, derandomize=True, deadline=None, database=None,
                    suppress_health_check=[HealthCheck.too_slow])

TINY = 5e-324  # the smallest subnormal
MIN_NORMAL = 2.2250738585072014e-308
BIG = 1.7976931348623157e308
ADVERSARIAL = [0.0, -0.0, TINY, -TINY, 3 * TINY, MIN_NORMAL, -MIN_NORMAL, MIN_NORMAL / 3, 1.0, -1.0,
               1.0 + 2.0 ** -52, 1.0 - 2.0 ** -53, 2.0 ** -53, 3 * 2.0 ** -54, 2.0 ** 53, 2.0 ** 53 + 2,
               0.1, 1 / 3, 1e16, -1e16, 1e300, -1e300, BIG, -BIG, BIG / 2, 2.0 ** 1023, math.inf, -math.inf]

FLOATS = st.one_of(st.sampled_from(ADVERSARIAL),
                   st.floats(allow_nan=False, allow_infinity=True, allow_subnormal=True),
                   st.floats(min_value=-4.0, max_value=4.0, allow_subnormal=True))


@st.composite
def enclosures(draw: st.DrawFn) -> tuple[float, float]:
    """An interval that holds at least one real: lo <= hi, lo < +inf, hi > -inf."""
    a, b = draw(FLOATS), draw(FLOATS)
    lo, hi = min(a, b), max(a, b)
    if lo == math.inf:
        lo = BIG
    if hi == -math.inf:
        hi = -BIG
    return lo, hi


@st.composite
def point_in(draw: st.DrawFn, iv: tuple[float, float]) -> Fraction:
    """A rational in [lo, hi]: an end, or a point between (rational weights), or, on an
    unbounded side, a finite point beyond the other end."""
    lo, hi = iv
    mode = draw(st.sampled_from(["lo", "hi", "mid"]))
    if mode == "lo" and math.isfinite(lo):
        return Fraction(lo)
    if mode == "hi" and math.isfinite(hi):
        return Fraction(hi)
    step = Fraction(draw(st.floats(min_value=0.0, max_value=BIG)))
    if math.isfinite(lo) and math.isfinite(hi):
        t = Fraction(draw(st.integers(0, 2 ** 20)), 2 ** 20)
        return Fraction(lo) + t * (Fraction(hi) - Fraction(lo))
    if math.isfinite(lo):
        return Fraction(lo) + step
    if math.isfinite(hi):
        return Fraction(hi) - step
    return Fraction(draw(st.floats(allow_nan=False, allow_infinity=False))) + 0 * step


def contains(lo: float, hi: float, x: Fraction) -> bool:
    assert not (math.isnan(lo) or math.isnan(hi)), (lo, hi)
    return (lo == -math.inf or Fraction(lo) <= x) and (hi == math.inf or x <= Fraction(hi))


def one(iv: tuple[float, float]) -> K.Iv:
    return np.array([iv[0]]), np.array([iv[1]])


def check(res: K.Iv, exact: Fraction) -> None:
    lo, hi = float(res[0][0]), float(res[1][0])
    assert lo <= hi
    assert contains(lo, hi, exact), (lo, hi, exact)


BINARY = [("add", K.iv_add, lambda x, y: x + y), ("sub", K.iv_sub, lambda x, y: x - y),
          ("mul", K.iv_mul, lambda x, y: x * y)]


@pytest.mark.parametrize("name,op,exact", BINARY, ids=[b[0] for b in BINARY])
@SETTINGS
@given(data=st.data())
def test_binary_operations_contain_the_exact_result(name, op, exact, data) -> None:
    a, b = data.draw(enclosures()), data.draw(enclosures())
    x, y = data.draw(point_in(a)), data.draw(point_in(b))
    check(op(one(a), one(b)), exact(x, y))


@SETTINGS
@given(data=st.data())
def test_division_contains_the_exact_quotient(data) -> None:
    a, b = data.draw(enclosures()), data.draw(enclosures())
    x, y = data.draw(point_in(a)), data.draw(point_in(b))
    res = K.iv_div(one(a), one(b))
    if y == 0:  # a quotient by 0 is undefined: only the unbounded enclosure is sound
        assert (float(res[0][0]), float(res[1][0])) == (-math.inf, math.inf)
        return
    check(res, x / y)
    check(K.iv_recip(one(b)), 1 / y)
    if b[0] >= 0:  # b known positive (the step graph's proof): 0 itself is not a value of b
        check(K.iv_div(one(a), one(b), positive=True), x / y)


@SETTINGS
@given(data=st.data())
def test_square_neg_and_scale_contain_the_exact_result(data) -> None:
    a = data.draw(enclosures())
    x = data.draw(point_in(a))
    check(K.iv_square(one(a)), x * x)
    assert float(K.iv_square(one(a))[0][0]) >= 0
    check(K.iv_neg(one(a)), -x)
    c = Fraction(data.draw(st.integers(-10 ** 6, 10 ** 6)), data.draw(st.integers(1, 10 ** 6)))
    check(K.iv_scale(one(a), c), x * c)


@SETTINGS
@given(data=st.data())
def test_a_batch_is_its_boxes_one_by_one(data) -> None:
    pairs = data.draw(st.lists(st.tuples(enclosures(), enclosures()), min_size=1, max_size=8))
    a = (np.array([p[0][0] for p in pairs]), np.array([p[0][1] for p in pairs]))
    b = (np.array([p[1][0] for p in pairs]), np.array([p[1][1] for p in pairs]))
    for op in (K.iv_add, K.iv_sub, K.iv_mul, K.iv_div):
        lo, hi = op(a, b)
        for j, (pa, pb) in enumerate(pairs):
            sl, sh = op(one(pa), one(pb))
            assert (lo[j], hi[j]) == (sl[0], sh[0])
    for pa, pb in pairs:  # the scalar Interval is the same kernel
        ia, ib = K.Interval(*pa), K.Interval(*pb)
        for got, op in ((ia + ib, K.iv_add), (ia - ib, K.iv_sub), (ia * ib, K.iv_mul), (ia / ib, K.iv_div)):
            assert bits(got) == bits(K.Interval.of_batch(op(one(pa), one(pb))))
        assert bits(ia.square()) == bits(K.Interval.of_batch(K.iv_square(one(pa))))
        assert bits(-ia) == bits(K.Interval.of_batch(K.iv_neg(one(pa))))
        c = Fraction(data.draw(st.integers(-10 ** 6, 10 ** 6)), data.draw(st.integers(1, 10 ** 6)))
        assert bits(ia.scale(c)) == bits(K.Interval.of_batch(K.iv_scale(one(pa), c)))


def bits(iv: K.Interval) -> tuple[str, str]:
    """The bounds bit for bit (the sign of a zero included)."""
    return float(iv.lo).hex(), float(iv.hi).hex()


@SETTINGS
@given(x=st.fractions() | st.integers(-(10 ** 400), 10 ** 400).map(Fraction), f=FLOATS)
def test_constants_are_enclosed_and_floats_stay_points(x: Fraction, f: float) -> None:
    lo, hi = K.const_bounds(x)
    assert contains(lo, hi, x)
    assert hi == lo or hi == math.nextafter(lo, math.inf)
    if math.isfinite(f):
        assert K.const_bounds(Fraction(f)) == (f, f)


@SETTINGS
@given(a=FLOATS, b=FLOATS)
def test_exact_sums_stay_exact_and_inexact_ones_step_outward(a: float, b: float) -> None:
    lo = float(K.add_down(np.array([a]), np.array([b]))[0])
    hi = float(K.add_up(np.array([a]), np.array([b]))[0])
    if math.isinf(a) and math.isinf(b) and a != b:  # inf - inf: no float sum; unbounded both ways
        assert (lo, hi) == (-math.inf, math.inf)
        return
    assert lo <= hi
    if math.isfinite(a) and math.isfinite(b):
        exact = Fraction(a) + Fraction(b)
        assert contains(lo, hi, exact)
        s = a + b
        if math.isfinite(s) and Fraction(s) == exact:
            assert lo == hi == s  # TwoSum's error term is 0: no step
        elif math.isfinite(s):
            assert hi == lo or hi == math.nextafter(lo, math.inf)  # one ulp wide, around the exact sum


@pytest.mark.parametrize("a,b", [(1.0, 2.0 ** -53), (1.0, -(2.0 ** -54)), (1.0, 3 * 2.0 ** -53),
                                 (2.0 ** 53, 1.0), (2.0 ** 53, 3.0), (-(2.0 ** 53), -1.0)])
def test_ties_round_outward_on_both_sides(a: float, b: float) -> None:
    """A sum exactly halfway between two floats (round-half-even picks one): the
    enclosure is the two floats around it."""
    exact = Fraction(a) + Fraction(b)
    lo = float(K.add_down(np.array([a]), np.array([b]))[0])
    hi = float(K.add_up(np.array([a]), np.array([b]))[0])
    assert Fraction(lo) < exact < Fraction(hi)
    assert math.nextafter(lo, math.inf) == hi


def test_signed_zeros_and_zero_factors() -> None:
    z, nz = one((0.0, 0.0)), one((-0.0, -0.0))
    unbounded = one((-math.inf, math.inf))
    assert (float(K.iv_add(z, nz)[0][0]), float(K.iv_add(z, nz)[1][0])) == (0.0, 0.0)
    assert float(K.sub_down(np.array([1.5]), np.array([1.5]))[0]) == 0.0  # x - x is exactly 0
    lo, hi = K.iv_mul(z, unbounded)  # 0 times any real is 0
    assert contains(float(lo[0]), float(hi[0]), Fraction(0)) and math.isfinite(lo[0]) and math.isfinite(hi[0])
    lo, hi = K.iv_div(z, one((-1.0, 1.0)))  # 0 / 0 is not defined: no bound
    assert (float(lo[0]), float(hi[0])) == (-math.inf, math.inf)
    lo, hi = K.iv_recip(one((0.0, 2.0)), positive=True)
    assert float(hi[0]) == math.inf and float(lo[0]) <= 0.5


def test_a_finite_sum_that_overflows_keeps_a_finite_bound() -> None:
    """1e300 + max-float is finite as a real: the float sum overflows to +inf, so the lower
    bound must step back to the largest float (both former implementations kept +inf)."""
    lo = float(K.add_down(np.array([1e300]), np.array([BIG]))[0])
    hi = float(K.add_up(np.array([-1e300]), np.array([-BIG]))[0])
    assert lo == BIG and hi == -BIG
    s = K.Interval(1e300, 1e300) + K.Interval(BIG, BIG)
    assert s.lo == BIG and s.hi == math.inf
