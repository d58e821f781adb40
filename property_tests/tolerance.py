"""Where float evaluation may differ from the exact mathematics, and by how much.

The statement the differential suite tests, for a float format with unit
roundoff u (2^-53 for float64, 2^-24 for float32) and smallest subnormal t:

1. **Metrics are correctly rounded.** TH is one division of the inputs, so the
   runtime reports exactly round(gap / v_host). TTC is two operations, so it
   reports exactly round(gap / round(v_host - v_lead)). Hence, while nothing
   overflows, |TH_f - TH| <= u |TH| + t and |TTC_f - TTC| <= 3u |TTC| + t.
   (Float subtraction is exact in sign, so "closing > 0" is never misjudged.)
2. **Segments can only be confused at a breakpoint.** The float backend compares
   TH_f with round(upto) where the mathematics compares TH with upto. The two
   disagree only if the breakpoint lies within the two roundings:
   |m - b| <= |m_f - m| + |round(b) - b|, i.e. a few ulps of the breakpoint.
   Where they disagree the float result is the *adjacent* segment's value (the
   other one-sided value of the cage there), not anything else.
3. **Segment values are accurate.** The value of the piece the float backend
   chose is slope * m + intercept up to 8u (|slope m| + |intercept|) + 4t: five
   roundings (slope, metric, product, intercept, sum) with slack.
4. **Arbitration is exact.** Saturation, b_pi = max(-a, 0), max and select do
   not round, so the float arbitration of the float cage demands equals the
   exact arbitration of those same demands (as numbers; the sign of a zero
   pedal is not specified: IEEE max(-0, +0) may return either).

Outside the envelope: if v_host - v_lead overflows (|closing| > the largest
float, speeds of ~1e308 m/s), round(closing) = inf and the float TTC is 0 where
the exact TTC is gap / closing in (0, 1); claim 1 still predicts the float value
bit for bit, claims 2 and 3 are stated only for a representable closing speed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import numpy as np

from cageverify.spec import Cage, Metric
from property_tests import oracle
from property_tests.oracle import ExactMetric


@dataclass(frozen=True)
class FloatFormat:
    """A binary floating-point format the runtime may compute in."""

    dtype: Any  # numpy scalar type
    unit_roundoff: Fraction  # u: half an ulp of 1
    tiny: Fraction  # smallest positive subnormal
    largest: Fraction

    @property
    def name(self) -> str:
        return np.dtype(self.dtype).name

    def round(self, x: Fraction) -> float:
        """x correctly rounded to this format (inf past the largest float), as a Python float.

        float(Fraction) is correctly rounded to double; for float32 rounding the
        double again is innocuous here because x is the exact result of one
        operation on float32 numbers (double has more than 2*24 + 2 bits).
        """
        try:
            d = float(x)
        except OverflowError:
            return math.inf if x > 0 else -math.inf
        if self.dtype is np.float64:
            return d
        with np.errstate(over="ignore"):
            return float(self.dtype(d))

    def exactly(self, x: float) -> Fraction:
        return Fraction(float(x))


F64 = FloatFormat(np.float64, Fraction(1, 2**53), Fraction(1, 2**1074),
                  Fraction(np.finfo(np.float64).max.item()))
F32 = FloatFormat(np.float32, Fraction(1, 2**24), Fraction(1, 2**149),
                  Fraction(float(np.finfo(np.float32).max)))
FORMATS = {"float64": F64, "float32": F32}


# ------------------------------------------------------------- claim 1: metrics


def model_metrics(fmt: FloatFormat, gap_m: float, v_host_mps: float,
                  v_lead_mps: float) -> dict[Metric, float]:
    """The float metrics the runtime must report, bit for bit (finite inputs)."""
    g, v, w = (Fraction(float(x)) for x in (gap_m, v_host_mps, v_lead_mps))
    if g <= 0:
        return {Metric.TIME_HEADWAY: 0.0, Metric.TIME_TO_COLLISION: 0.0}
    th = fmt.round(g / v) if v > 0 else math.inf
    closing = fmt.round(v - w)
    if closing <= 0:
        ttc = math.inf
    elif math.isinf(closing):
        ttc = 0.0  # a finite gap over an overflowed closing speed
    else:
        ttc = fmt.round(g / Fraction(closing))
    return {Metric.TIME_HEADWAY: th, Metric.TIME_TO_COLLISION: ttc}


def closing_representable(fmt: FloatFormat, v_host_mps: float, v_lead_mps: float) -> bool:
    return math.isfinite(fmt.round(Fraction(float(v_host_mps)) - Fraction(float(v_lead_mps))))


def metric_error_bound(fmt: FloatFormat, metric: Metric, m: Fraction) -> Fraction:
    """|m_f - m| allowed by claim 1 while nothing overflows."""
    k = 1 if metric is Metric.TIME_HEADWAY else 3
    return k * fmt.unit_roundoff * abs(m) + fmt.tiny


# ------------------------------------------------------------- claims 2 and 3: cages


def float_segment_index(fmt: FloatFormat, cage: Cage, m_f: float) -> int:
    """The piece a float evaluation picks for a float metric: compare with the
    rounded bounds. Written here from the semantics, not taken from the rules."""
    if math.isinf(m_f):
        return len(cage.segments)
    x = Fraction(m_f)
    for i, seg in enumerate(cage.segments):
        if x <= Fraction(fmt.round(seg.upto)):
            return i
    return len(cage.segments)


def value_tolerance(fmt: FloatFormat, cage: Cage, index: int, m: Fraction) -> Fraction:
    """Claim 3: how far the float value of piece ``index`` may be from the exact one."""
    if index == len(cage.segments):
        slope, intercept = Fraction(0), cage.above
    else:
        slope, intercept = cage.segments[index].slope, cage.segments[index].intercept
    return 8 * fmt.unit_roundoff * (abs(slope * m) + abs(intercept)) + 4 * fmt.tiny


def show(x: Fraction) -> str:
    """A short rendering of an exact value (its nearest double; huge ones as inf)."""
    try:
        return repr(float(x))
    except OverflowError:
        return "inf" if x > 0 else "-inf"


@dataclass(frozen=True)
class CageCheck:
    """The outcome of checking one float cage demand against the exact semantics."""

    ok: bool
    why: str
    adjacent: bool  # the float backend chose a segment the exact metric is not in


def check_cage(fmt: FloatFormat, cage: Cage, m: ExactMetric, m_f: float, brake_f: float) -> CageCheck:
    """Claims 2 and 3 for one cage at one state (metric exact ``m``, float ``m_f``)."""
    if not math.isfinite(brake_f):
        return CageCheck(False, f"non-finite demand {brake_f!r}", False)
    i = oracle.segment_index(cage, m)
    j = float_segment_index(fmt, cage, m_f)
    if m is None:  # an infinite metric is flagged, not computed: no rounding at all
        if j != i:
            return CageCheck(False, f"+inf metric reported as {m_f!r}", False)
        want = cage.above
        tol = value_tolerance(fmt, cage, i, Fraction(0))
        got = Fraction(brake_f)
        return CageCheck(abs(got - want) <= tol, f"at +inf: {brake_f!r} vs exact {want}", False)
    if j != i:
        x_f = Fraction(m_f) if math.isfinite(m_f) else None
        lo, hi = min(i, j), max(i, j)
        for k in range(lo, hi):  # every breakpoint between the two pieces
            b = cage.segments[k].upto
            b_f = Fraction(fmt.round(b))
            slack = (abs(x_f - m) if x_f is not None else fmt.largest) + abs(b_f - b)
            if abs(m - b) > slack:
                return CageCheck(False, f"float picked piece {j}, exact {i}, but breakpoint {b} "
                                        f"is {show(abs(m - b))} from the metric (slack "
                                        f"{show(slack)})", True)
    want = oracle.piece_value(cage, j, m)
    tol = value_tolerance(fmt, cage, j, m)
    got = Fraction(brake_f)
    if abs(got - want) <= tol:
        return CageCheck(True, "", j != i)
    return CageCheck(False, f"piece {j} (exact piece {i}) at metric {show(m)}: float {brake_f!r}, "
                            f"exact {show(want)}, tolerance {show(tol)}", j != i)
