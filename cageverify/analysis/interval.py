"""The one interval kernel: closed intervals of reals with float bounds, vectorised.

An enclosure is a pair of arrays ``(lo, hi)``, one entry per box; the scalar
:class:`Interval` is a batch of one and goes through the same operations. One
rounding policy holds everywhere: a bound is the float result stepped one ulp
outward (``nextafter``) unless that float result is known to be exact (a sum or
difference whose TwoSum error term is 0, a product with a factor 0, a negation), and
an undefined float result (``inf - inf``) becomes the unbounded side. An enclosure
computed from enclosures that contain some reals therefore contains the exact real
result (tests/test_interval_kernel.py checks every operation against exact rationals).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import numpy as np

_INF = math.inf
_MAX_FLOAT = 1.7976931348623157e308

Arr = np.ndarray
Iv = tuple[Arr, Arr]  # (lo, hi), one entry per box
Tri = Arr  # int8: 1 true, 0 false, -1 undecided

ROUNDING_UNIT = 2.0 ** -52  # bounds the relative rounding error of one float operation (2^-53), with room


# ---------------------------------------------------------------- rounding of one float
def round_down(x: float) -> float:
    """The next float below x (x itself if infinite): one float bound stepped outward."""
    return math.nextafter(x, -_INF) if math.isfinite(x) else x


def round_up(x: float) -> float:
    """The next float above x (x itself if infinite)."""
    return math.nextafter(x, _INF) if math.isfinite(x) else x


def fsum_up(xs: Sequence[float]) -> float:
    """An upper bound of a sum of magnitudes (fsum is correctly rounded; 0 stays exact)."""
    t = math.fsum(xs)
    return t if t == 0 else round_up(t)


def const_bounds(x: Fraction) -> tuple[float, float]:
    """The floats just enclosing the rational ``x`` (one float if x is one)."""
    try:
        f = float(x)
    except OverflowError:  # beyond the largest float
        return (_MAX_FLOAT, _INF) if x > 0 else (-_INF, -_MAX_FLOAT)
    fx = Fraction(f)
    return (f if fx <= x else round_down(f)), (f if fx >= x else round_up(f))


# ---------------------------------------------------------------- rounding of arrays
def next_down(x: Arr) -> Arr:
    """The next float below each entry (+inf steps to the largest float)."""
    with np.errstate(all="ignore"):
        return np.nextafter(x, -_INF)


def next_up(x: Arr) -> Arr:
    """The next float above each entry (-inf steps to the lowest float)."""
    with np.errstate(all="ignore"):
        return np.nextafter(x, _INF)


def _two_sum(a: Arr, b: Arr) -> tuple[Arr, Arr, Arr]:
    """The float sum s of a + b, the sign-carrying error term e (Knuth's TwoSum: a + b =
    s + e exactly where s is finite), and where the sum of two finite floats overflowed."""
    with np.errstate(all="ignore"):
        s = a + b
        bb = s - a
        e = (a - (s - bb)) + (b - bb)
        overflow = np.isinf(s) & np.isfinite(a) & np.isfinite(b)
    return s, e, overflow


def add_down(a: Arr, b: Arr) -> Arr:
    """a + b rounded down: the float sum, stepped down only where it is inexact, so an
    exact sum (0 included) stays exact; a finite sum that overflowed to +inf steps down
    to the largest float; ``-inf`` where the float sum is undefined (inf - inf)."""
    s, e, overflow = _two_sum(a, b)
    step = (np.isfinite(s) & (e < 0)) | (overflow & (s > 0))
    return np.where(step, next_down(s), np.where(np.isnan(s), -_INF, s))


def add_up(a: Arr, b: Arr) -> Arr:
    """a + b rounded up (as :func:`add_down`)."""
    s, e, overflow = _two_sum(a, b)
    step = (np.isfinite(s) & (e > 0)) | (overflow & (s < 0))
    return np.where(step, next_up(s), np.where(np.isnan(s), _INF, s))


def sub_down(a: Arr, b: Arr) -> Arr:
    """a - b rounded down (negation is exact)."""
    return add_down(a, -b)


def sub_up(a: Arr, b: Arr) -> Arr:
    """a - b rounded up."""
    return add_up(a, -b)


def _bound_product(a: Arr, b: Arr) -> Arr:
    with np.errstate(all="ignore"):
        p = a * b
    return np.where((a == 0) | (b == 0), 0.0, p)  # a bound of 0 times an unbounded one: the product of reals is 0


# ---------------------------------------------------------------- operations on enclosures
def iv_add(a: Iv, b: Iv) -> Iv:
    """The sum of two enclosures, per box."""
    return add_down(a[0], b[0]), add_up(a[1], b[1])


def iv_sub(a: Iv, b: Iv) -> Iv:
    """The difference of two enclosures, per box."""
    return sub_down(a[0], b[1]), sub_up(a[1], b[0])


def iv_neg(a: Iv) -> Iv:
    """The negation of an enclosure (exact)."""
    return -a[1], -a[0]


def iv_mul(a: Iv, b: Iv) -> Iv:
    """The product of two enclosures, per box."""
    ps = [_bound_product(x, y) for x in a for y in b]
    lo = np.minimum(np.minimum(ps[0], ps[1]), np.minimum(ps[2], ps[3]))
    hi = np.maximum(np.maximum(ps[0], ps[1]), np.maximum(ps[2], ps[3]))
    return next_down(lo), next_up(hi)


def iv_square(a: Iv) -> Iv:
    """The square of an enclosure, per box (never below 0)."""
    lo, hi = a
    with np.errstate(all="ignore"):
        l2, h2 = lo * lo, hi * hi
    out_lo = np.where(lo >= 0, l2, np.where(hi <= 0, h2, 0.0))
    out_hi = np.where(lo >= 0, h2, np.where(hi <= 0, l2, np.maximum(l2, h2)))
    return np.where(out_lo > 0, next_down(out_lo), out_lo), next_up(out_hi)


def iv_recip(b: Iv, positive: bool = False) -> Iv:
    """1 / b per box; unbounded where b may hold 0 (unless ``positive``: b proved > 0)."""
    lo, hi = b
    with np.errstate(all="ignore"):
        r_lo = np.where(np.isfinite(hi), 1.0 / hi, 0.0)
        r_hi = np.where(lo == 0, _INF, 1.0 / np.where(lo == 0, 1.0, lo))
    ok = (lo > 0) | (hi < 0) | (positive & (lo >= 0))
    r_lo, r_hi = next_down(r_lo), next_up(r_hi)
    return np.where(ok, r_lo, -_INF), np.where(ok, r_hi, _INF)


def iv_div(a: Iv, b: Iv, positive: bool = False) -> Iv:
    """a / b per box, as a * (1 / b); unbounded where b may hold 0 (a quotient by 0 is
    not defined, so not even a = 0 bounds it), unless ``positive``."""
    lo, hi = b
    ok = (lo > 0) | (hi < 0) | (positive & (lo >= 0))
    q_lo, q_hi = iv_mul(a, iv_recip(b, positive))
    return np.where(ok, q_lo, -_INF), np.where(ok, q_hi, _INF)


def const_boxes(x: Fraction, m: int) -> Iv:
    """The enclosure of the rational ``x`` in each of ``m`` boxes."""
    lo, hi = const_bounds(x)
    return np.full(m, lo), np.full(m, hi)


def iv_scale(a: Iv, c: Fraction) -> Iv:
    """a * c for a rational constant c, per box."""
    return iv_mul(a, const_boxes(c, len(a[0])))


def take_boxes(v: Any, idx: Arr) -> Any:
    """The boxes ``idx`` of an enclosure (lo, hi) or of a decision array."""
    if isinstance(v, tuple):
        return v[0][idx], v[1][idx]
    return v[idx]


# ---------------------------------------------------------------- the scalar case: a batch of one
@dataclass(frozen=True)
class Interval:
    """A closed interval of reals with float bounds (+-inf allowed); its arithmetic is the
    kernel's on a batch of one box."""

    lo: float
    hi: float

    @staticmethod
    def of(x: Fraction) -> Interval:
        return Interval(*const_bounds(x))

    @staticmethod
    def span(lo: Fraction, hi: Fraction) -> Interval:
        return Interval(const_bounds(lo)[0], const_bounds(hi)[1])

    @property
    def is_point(self) -> bool:
        return self.lo == self.hi and math.isfinite(self.lo)

    @property
    def finite(self) -> bool:
        return math.isfinite(self.lo) and math.isfinite(self.hi)

    def hull(self, o: Interval) -> Interval:
        return Interval(min(self.lo, o.lo), max(self.hi, o.hi))

    def batch(self) -> Iv:
        """This interval as an enclosure of one box."""
        return np.array([self.lo], dtype=float), np.array([self.hi], dtype=float)

    @staticmethod
    def of_batch(v: Iv) -> Interval:
        """The interval of a one-box enclosure."""
        return Interval(float(v[0][0]), float(v[1][0]))

    # The operators below are the kernel's operations on one box, written on Python
    # floats (a numpy call per bound costs more than the arithmetic): the same rounding
    # policy line by line, and tests/test_interval_kernel.py holds them bit for bit equal
    # to the batch operations on adversarial operands.
    def __add__(self, o: Interval) -> Interval:
        return Interval(_add_down1(self.lo, o.lo), _add_up1(self.hi, o.hi))

    def __sub__(self, o: Interval) -> Interval:
        return Interval(_add_down1(self.lo, -o.hi), _add_up1(self.hi, -o.lo))

    def __neg__(self) -> Interval:
        return Interval(-self.hi, -self.lo)

    def __mul__(self, o: Interval) -> Interval:
        return Interval(*_mul1(self.lo, self.hi, o.lo, o.hi))

    def __truediv__(self, o: Interval) -> Interval:
        lo, hi = o.lo, o.hi
        if not (lo > 0 or hi < 0):
            return Interval(-_INF, _INF)
        r_lo, r_hi = _recip1(lo, hi)
        return Interval(*_mul1(self.lo, self.hi, r_lo, r_hi))

    def square(self) -> Interval:
        lo, hi = self.lo, self.hi
        l2, h2 = lo * lo, hi * hi
        if lo >= 0:
            out_lo, out_hi = l2, h2
        elif hi <= 0:
            out_lo, out_hi = h2, l2
        else:
            out_lo, out_hi = 0.0, max(l2, h2)
        return Interval(math.nextafter(out_lo, -_INF) if out_lo > 0 else out_lo, math.nextafter(out_hi, _INF))

    def scale(self, c: Fraction) -> Interval:
        """self * c for a rational constant c."""
        return Interval(*_mul1(self.lo, self.hi, *const_bounds(c)))


def _add_down1(a: float, b: float) -> float:
    """:func:`add_down` of one pair."""
    s = a + b
    if s != s:
        return -_INF
    if math.isinf(s):
        return math.nextafter(s, -_INF) if s > 0 and math.isfinite(a) and math.isfinite(b) else s
    bb = s - a
    return math.nextafter(s, -_INF) if (a - (s - bb)) + (b - bb) < 0 else s


def _add_up1(a: float, b: float) -> float:
    """:func:`add_up` of one pair."""
    s = a + b
    if s != s:
        return _INF
    if math.isinf(s):
        return math.nextafter(s, _INF) if s < 0 and math.isfinite(a) and math.isfinite(b) else s
    bb = s - a
    return math.nextafter(s, _INF) if (a - (s - bb)) + (b - bb) > 0 else s


def _bound_product1(a: float, b: float) -> float:
    return 0.0 if a == 0 or b == 0 else a * b


def _mul1(alo: float, ahi: float, blo: float, bhi: float) -> tuple[float, float]:
    """:func:`iv_mul` of one box."""
    ps = (_bound_product1(alo, blo), _bound_product1(alo, bhi), _bound_product1(ahi, blo), _bound_product1(ahi, bhi))
    return math.nextafter(min(ps), -_INF), math.nextafter(max(ps), _INF)


def _recip1(lo: float, hi: float) -> tuple[float, float]:
    """:func:`iv_recip` of one box that excludes 0."""
    r_lo = (1.0 / hi if hi != 0 else math.copysign(_INF, hi)) if math.isfinite(hi) else 0.0
    r_hi = _INF if lo == 0 else 1.0 / lo
    return math.nextafter(r_lo, -_INF), math.nextafter(r_hi, _INF)


def decide_comparison(op: str, a: Interval, b: Interval) -> bool | None:
    """``a < b`` (op "lt") or ``a <= b`` ("le") for every pair of values: True, False, or None if undecided."""
    if op == "lt":
        if a.hi < b.lo:
            return True
        if a.lo >= b.hi:
            return False
    else:
        if a.hi <= b.lo:
            return True
        if a.lo > b.hi:
            return False
    return None


def meet(a: Interval, lo: float, hi: float) -> Interval | None:
    """a intersected with [lo, hi], None if empty."""
    r = Interval(max(a.lo, lo), min(a.hi, hi))
    return r if r.lo <= r.hi else None


__all__ = ["ROUNDING_UNIT", "Arr", "Interval", "Iv", "Tri", "add_down", "add_up", "const_bounds", "const_boxes",
           "decide_comparison", "fsum_up", "iv_add", "iv_div", "iv_mul", "iv_neg", "iv_recip", "iv_scale",
           "iv_square", "iv_sub", "meet", "next_down", "next_up", "round_down", "round_up", "sub_down", "sub_up",
           "take_boxes"]
