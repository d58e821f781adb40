"""Outward-rounded interval operations on arrays: one enclosure (lo, hi) per box, every
bound rounded away from the exact value, so a union of boxes maps soundly in one pass."""

from __future__ import annotations

import contextlib
import math
from fractions import Fraction
from typing import Any

import numpy as np

from cageverify.analysis.interval import Interval

_INF = math.inf
_QUIET = contextlib.nullcontext()  # the evaluation runs under one np.errstate(all="ignore")

Arr = np.ndarray
Iv = tuple[Arr, Arr]  # (lo, hi), one entry per box
Tri = Arr  # int8: 1 true, 0 false, -1 undecided


def next_down(x: Arr) -> Arr:
    """The next float below each entry."""
    return np.nextafter(x, -_INF)


def next_up(x: Arr) -> Arr:
    """The next float above each entry."""
    return np.nextafter(x, _INF)


def sub_down(a: Arr, b: Arr) -> Arr:
    """a - b rounded down: the float difference, stepped down only where it is inexact
    (TwoSum's error term), so an exact 0 stays 0."""
    with _QUIET:
        s = a - b
        bb = s - a
        err = (a - (s - bb)) + (-b - bb)
    return np.where(np.isfinite(s) & (err < 0), next_down(s), np.where(np.isnan(s), -_INF, s))


def sub_up(a: Arr, b: Arr) -> Arr:
    """a - b rounded up (as :func:`sub_down`)."""
    with _QUIET:
        s = a - b
        bb = s - a
        err = (a - (s - bb)) + (-b - bb)
    return np.where(np.isfinite(s) & (err > 0), next_up(s), np.where(np.isnan(s), _INF, s))


def const_bounds(x: Fraction) -> tuple[float, float]:
    """The floats just enclosing the rational ``x``."""
    iv = Interval.of(x)
    return iv.lo, iv.hi


def _mulb(a: Arr, b: Arr) -> Arr:
    with _QUIET:
        p = a * b
    return np.where((a == 0) | (b == 0), 0.0, p)  # a bound of 0 times an unbounded one: 0


def iv_mul(a: Iv, b: Iv) -> Iv:
    """The product of two enclosures, per box."""
    ps = [_mulb(x, y) for x in a for y in b]
    lo = np.minimum(np.minimum(ps[0], ps[1]), np.minimum(ps[2], ps[3]))
    hi = np.maximum(np.maximum(ps[0], ps[1]), np.maximum(ps[2], ps[3]))
    return next_down(lo), next_up(hi)


def iv_square(a: Iv) -> Iv:
    """The square of an enclosure, per box (never below 0)."""
    lo, hi = a
    with _QUIET:
        l2, h2 = lo * lo, hi * hi
    out_lo = np.where(lo >= 0, l2, np.where(hi <= 0, h2, 0.0))
    out_hi = np.where(lo >= 0, h2, np.where(hi <= 0, l2, np.maximum(l2, h2)))
    return np.where(out_lo > 0, next_down(out_lo), out_lo), next_up(out_hi)


def iv_recip(b: Iv, positive: bool) -> Iv:
    """1 / b per box; unbounded where b may hold 0 (unless ``positive``: b proved > 0)."""
    lo, hi = b
    with _QUIET:
        r_lo = np.where(np.isfinite(hi), 1.0 / hi, 0.0)
        r_hi = np.where(lo == 0, _INF, 1.0 / np.where(lo == 0, 1.0, lo))
    ok = (lo > 0) | (hi < 0) | (positive & (lo >= 0))
    r_lo, r_hi = next_down(r_lo), next_up(r_hi)
    return np.where(ok, r_lo, -_INF), np.where(ok, r_hi, _INF)


def const_boxes(x: Fraction, m: int) -> Iv:
    """The enclosure of the rational ``x`` in each of ``m`` boxes."""
    lo, hi = const_bounds(x)
    return np.full(m, lo), np.full(m, hi)


def take_boxes(v: Any, idx: Arr) -> Any:
    """The boxes ``idx`` of an enclosure (lo, hi) or of a decision array."""
    if isinstance(v, tuple):
        return v[0][idx], v[1][idx]
    return v[idx]


__all__ = ["Arr", "Iv", "Tri", "const_bounds", "const_boxes", "iv_mul", "iv_recip", "iv_square", "next_down",
           "next_up", "sub_down", "sub_up", "take_boxes"]
