"""Closed intervals of reals with float bounds, and their outward-rounded operations.

Every result is stepped outward by an ulp (``nextafter``), so an interval computed
from intervals that contain some reals contains the exact real result: the scalar
arithmetic under the enclosures of :mod:`cageverify.analysis.enclosure` and the
boxes of :mod:`cageverify.analysis.paving`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from fractions import Fraction

_INF = math.inf


def round_down(x: float) -> float:
    """The next float below x (x itself if infinite)."""
    return math.nextafter(x, -_INF) if math.isfinite(x) else x


def round_up(x: float) -> float:
    """The next float above x (x itself if infinite)."""
    return math.nextafter(x, _INF) if math.isfinite(x) else x


@dataclass(frozen=True)
class Interval:
    """A closed interval of reals with float bounds (+-inf allowed), rounded outward."""

    lo: float
    hi: float

    @staticmethod
    def of(x: Fraction) -> Interval:
        f = float(x)
        fx = Fraction(f)
        lo = f if fx <= x else round_down(f)
        hi = f if fx >= x else round_up(f)
        return Interval(lo, hi)

    @staticmethod
    def span(lo: Fraction, hi: Fraction) -> Interval:
        return Interval(Interval.of(lo).lo, Interval.of(hi).hi)

    @property
    def is_point(self) -> bool:
        return self.lo == self.hi and math.isfinite(self.lo)

    @property
    def finite(self) -> bool:
        return math.isfinite(self.lo) and math.isfinite(self.hi)

    def hull(self, o: Interval) -> Interval:
        return Interval(min(self.lo, o.lo), max(self.hi, o.hi))


def _bound_product(a: float, b: float) -> float:
    if a == 0 or b == 0:
        return 0.0  # a bound of 0 times an unbounded one: the product of reals is 0
    return a * b


def iv_add(a: Interval, b: Interval) -> Interval:
    return Interval(round_down(a.lo + b.lo), round_up(a.hi + b.hi))


def iv_neg(a: Interval) -> Interval:
    return Interval(-a.hi, -a.lo)


def iv_mul(a: Interval, b: Interval) -> Interval:
    ps = [_bound_product(x, y) for x in (a.lo, a.hi) for y in (b.lo, b.hi)]
    return Interval(round_down(min(ps)), round_up(max(ps)))


def iv_square(a: Interval) -> Interval:
    if a.lo >= 0:
        return Interval(round_down(a.lo * a.lo), round_up(a.hi * a.hi))
    if a.hi <= 0:
        return Interval(round_down(a.hi * a.hi), round_up(a.lo * a.lo))
    return Interval(0.0, round_up(max(a.lo * a.lo, a.hi * a.hi)))


def iv_recip(b: Interval) -> Interval:
    if b.lo > 0 or b.hi < 0:
        lo = 1.0 / b.hi if math.isfinite(b.hi) else 0.0
        hi = 1.0 / b.lo if math.isfinite(b.lo) else 0.0
        return Interval(round_down(lo), round_up(hi))
    return Interval(-_INF, _INF)


def iv_div(a: Interval, b: Interval) -> Interval:
    if b.lo > 0 or b.hi < 0:
        return iv_mul(a, iv_recip(b))
    return Interval(-_INF, _INF)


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


def iv_scale(a: Interval, c: Fraction) -> Interval:
    """a * c for a rational constant c, rounded outward."""
    return iv_mul(a, Interval.of(c))


ROUNDING_UNIT = 2.0 ** -52  # bounds the relative rounding error of one float operation (2^-53), with room


def fsum_up(xs: Sequence[float]) -> float:
    """An upper bound of a sum of magnitudes (fsum is correctly rounded; 0 stays exact)."""
    t = math.fsum(xs)
    return t if t == 0 else round_up(t)
