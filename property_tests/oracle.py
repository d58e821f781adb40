"""An independent exact-rational statement of the cage semantics, for the suites.

This is the *statement* side of the property tests: it is written from the
semantics in the docstring of :mod:`cageverify.rules` (PAPER.md eq. (11)-(13),
made explicit) and never calls :mod:`cageverify.rules` or :mod:`cageverify.ops`,
so a bug in the executable twin cannot hide by being shared with its check.
Only the spec dataclasses are reused (they hold the numbers, not the rules).

Conventions: exact values are :class:`~fractions.Fraction`; a metric of +inf
is ``None``; an input is a float or a Fraction, and a non-finite float input is
a *fault*.

Besides the pointwise semantics, the module decides the per-cage obligations of
:mod:`cageverify.prover.obligations` exactly, from the breakpoints alone: a
piecewise-affine function on [0, inf] attains its extremes, its decreases and
its jumps at the ends of its pieces, so a finite set of points decides
``<cage>.range``, ``<cage>.monotone``, ``<cage>.continuity`` and
``<cage>.full_brake_at_contact``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from fractions import Fraction
from itertools import pairwise

from cageverify.spec import Cage, CageSpec, Metric

ZERO = Fraction(0)
ONE = Fraction(1)

#: an input value as the suites feed it: a float (possibly non-finite) or an exact rational
Number = float | Fraction
#: an exact metric value, ``None`` meaning +inf
ExactMetric = Fraction | None


def is_finite(x: Number) -> bool:
    return isinstance(x, Fraction) or math.isfinite(x)


def exact(x: Number) -> Fraction:
    """The exact rational value of a finite float or Fraction."""
    if isinstance(x, Fraction):
        return x
    if not math.isfinite(x):
        raise ValueError(f"{x!r} has no exact value")
    return Fraction(x)


# ------------------------------------------------------------- semantics


def time_headway(gap_m: Fraction, v_host_mps: Fraction) -> ExactMetric:
    """TH = gap / v_host [s]; contact (gap <= 0) is 0; a host at rest or reversing is +inf."""
    if gap_m <= 0:
        return ZERO
    if v_host_mps <= 0:
        return None
    return gap_m / v_host_mps


def time_to_collision(gap_m: Fraction, v_host_mps: Fraction, v_lead_mps: Fraction) -> ExactMetric:
    """TTC = gap / (v_host - v_lead) [s]; contact is 0; a constant or opening gap is +inf."""
    if gap_m <= 0:
        return ZERO
    closing = v_host_mps - v_lead_mps
    if closing <= 0:
        return None
    return gap_m / closing


def metric_of(metric: Metric, gap_m: Fraction, v_host_mps: Fraction, v_lead_mps: Fraction) -> ExactMetric:
    if metric is Metric.TIME_HEADWAY:
        return time_headway(gap_m, v_host_mps)
    return time_to_collision(gap_m, v_host_mps, v_lead_mps)


def segment_index(cage: Cage, m: ExactMetric, *, closed_right: bool = True) -> int:
    """Which piece holds ``m``: a segment's index, or ``len(cage.segments)`` for
    the ``above`` piece (past the last bound, and +inf).

    Segment i covers (upto[i-1], upto[i]]; ``closed_right=False`` gives each
    breakpoint to the piece on its right (the right-hand limit there).
    """
    if m is None:
        return len(cage.segments)
    for i, seg in enumerate(cage.segments):
        if m < seg.upto or (closed_right and m == seg.upto):
            return i
    return len(cage.segments)


def piece_value(cage: Cage, index: int, m: Fraction) -> Fraction:
    """The affine formula of piece ``index`` evaluated at ``m`` (inside the piece or not)."""
    if index == len(cage.segments):
        return cage.above
    seg = cage.segments[index]
    return seg.slope * m + seg.intercept


def cage_value(cage: Cage, m: ExactMetric, *, closed_right: bool = True) -> Fraction:
    """The cage's brake demand at an exact metric value (``None`` = +inf gives ``above``)."""
    if m is None:
        return cage.above
    return piece_value(cage, segment_index(cage, m, closed_right=closed_right), m)


@dataclass(frozen=True)
class Arbitrated:
    """The applied command by eq. (13), exactly."""

    demand: Fraction
    throttle: Fraction
    brake: Fraction
    action: Fraction
    intervened: bool


def saturate(action: Fraction) -> Fraction:
    return min(max(action, -ONE), ONE)


def policy_brake(action: Fraction) -> Fraction:
    """b_pi = max(-a, 0) of the saturated action."""
    return max(-saturate(action), ZERO)


def arbitrate(demands: Sequence[Fraction], action: Fraction | None, fault: bool) -> Arbitrated:
    """Max-arbitration: a fault or a demand above b_pi overrides the policy."""
    if fault:  # every cage demands 1 on a fault: throttle 0, brake 1
        return Arbitrated(ONE, ZERO, ONE, -ONE, True)
    if action is None:
        raise ValueError("a finite action is needed when there is no fault")
    demand = max(demands)
    a = saturate(action)
    b_pi = policy_brake(action)
    if demand > b_pi:
        return Arbitrated(demand, ZERO, demand, -demand, True)
    return Arbitrated(demand, max(a, ZERO), b_pi, a, False)


@dataclass(frozen=True)
class Expected:
    """What the spec computes for one sample (metrics are meaningless on a fault)."""

    fault: bool
    metrics: dict[Metric, ExactMetric]
    cage_brake: dict[str, Fraction]
    arbitration: Arbitrated


def evaluate(spec: CageSpec, gap_m: Number, v_host_mps: Number, v_lead_mps: Number,
             action: Number) -> Expected:
    """The whole semantics for one sample."""
    fault = not all(is_finite(x) for x in (gap_m, v_host_mps, v_lead_mps, action))
    if fault:
        brakes = {c.name: ONE for c in spec.cages}
        return Expected(True, {}, brakes, arbitrate(list(brakes.values()), None, True))
    g, v, w, a = (exact(x) for x in (gap_m, v_host_mps, v_lead_mps, action))
    ms = {m: metric_of(m, g, v, w) for m in Metric}
    brakes = {c.name: cage_value(c, ms[c.metric]) for c in spec.cages}
    return Expected(False, ms, brakes, arbitrate(list(brakes.values()), a, False))


# ------------------------------------------------------------- exact decisions


@dataclass(frozen=True)
class Piece:
    """A piece of a cage restricted to metric values in [0, inf): (lo, hi] or [lo, hi]."""

    index: int
    lo: Fraction
    lo_closed: bool
    hi: Fraction | None  # None: unbounded (the ``above`` piece, which also holds +inf)
    slope: Fraction
    intercept: Fraction

    def at(self, m: Fraction) -> Fraction:
        return self.slope * m + self.intercept

    @property
    def has_length(self) -> bool:
        return self.hi is None or self.hi > self.lo


def pieces(cage: Cage) -> list[Piece]:
    """The cage's pieces that meet [0, inf), in ascending order of metric."""
    out: list[Piece] = []
    prev: Fraction | None = None  # the previous bound; None is -inf
    for i, seg in enumerate(cage.segments):
        if seg.upto >= 0:
            below_zero = prev is None or prev < 0
            lo = ZERO if below_zero else prev
            assert lo is not None
            out.append(Piece(i, lo, below_zero, seg.upto, seg.slope, seg.intercept))
        prev = seg.upto
    below_zero = prev is None or prev < 0
    lo = ZERO if below_zero or prev is None else prev
    out.append(Piece(len(cage.segments), lo, below_zero, None, ZERO, cage.above))
    return out


def _end_values(p: Piece) -> list[Fraction]:
    """Values at both ends of a piece (an open end by its limit)."""
    vals = [p.at(p.lo)]
    if p.hi is not None:
        vals.append(p.at(p.hi))
    return vals


def range_holds(cage: Cage) -> bool:
    """``<cage>.range``: 0 <= brake <= 1 on [0, inf]. Leaving [0, 1] is an open
    condition, so an open end whose limit is outside already has points outside."""
    return all(ZERO <= v <= ONE for p in pieces(cage) for v in _end_values(p))


def value_bounds(cage: Cage) -> tuple[Fraction, Fraction]:
    """(inf, sup) of the cage over [0, inf] (limits at open ends included)."""
    vals = [v for p in pieces(cage) for v in _end_values(p)]
    return min(vals), max(vals)


def monotone_holds(cage: Cage) -> bool:
    """``<cage>.monotone``: never increasing in the metric on [0, inf]."""
    ps = pieces(cage)
    for p in ps:
        if p.has_length and p.slope > 0:
            return False
    for p, q in pairwise(ps):
        assert p.hi is not None
        if p.at(p.hi) < q.at(p.hi):  # q's values just right of the bound exceed p's at it
            return False
    return True


def continuity_holds(cage: Cage) -> bool:
    """``<cage>.continuity``: at every breakpoint >= 0 the closed-right value
    equals the right-hand limit."""
    ps = pieces(cage)
    return all(p.hi is None or p.at(p.hi) == q.at(p.hi) for p, q in pairwise(ps))


def jump_points(cage: Cage) -> list[Fraction]:
    """The breakpoints >= 0 where the cage jumps."""
    ps = pieces(cage)
    return [p.hi for p, q in pairwise(ps)
            if p.hi is not None and p.at(p.hi) != q.at(p.hi)]


def full_brake_at_contact_holds(cage: Cage) -> bool:
    """``<cage>.full_brake_at_contact``: contact gives metric 0, which must give 1."""
    return cage_value(cage, ZERO) == ONE


def ttc_opening_gap_holds(spec: CageSpec) -> bool:
    """``semantics.ttc_opening_gap``: an opening gap is TTC = +inf, which brakes ``above``."""
    return all(c.above <= 0 for c in spec.cages if c.metric is Metric.TIME_TO_COLLISION)


def lipschitz(cage: Cage) -> Fraction:
    """The largest |slope| of the cage's pieces: a bound on |f(x) - f(y)| / |x - y| without jumps."""
    return max((abs(s.slope) for s in cage.segments), default=ZERO)


def sample_metrics(cage: Cage, *, h: Fraction = Fraction(1, 10**12)) -> list[ExactMetric]:
    """Dense exact sample points of a cage's metric over [0, inf], ascending, +inf
    last: 0, every breakpoint >= 0 and its neighbours at distance ``h``, midpoints,
    and points far past the last bound."""
    bounds = sorted(b for b in cage.bounds if b >= 0)
    pts: set[Fraction] = {ZERO, Fraction(1, 10**9)}
    for b in bounds:
        pts.update({b, b + h, b - h, b + Fraction(1, 1000), b - Fraction(1, 1000)})
    for lo, hi in zip([ZERO, *bounds], [*bounds, None], strict=False):
        if hi is not None:
            pts.add((lo + hi) / 2)
    last = bounds[-1] if bounds else ZERO
    pts.update({last + 1, 2 * last + 10, Fraction(10**6)})
    return [*sorted(p for p in pts if p >= 0), None]


def _candidates(cages: Sequence[Cage], limit: Fraction) -> list[ExactMetric]:
    """Metric values in (0, inf] where, if anywhere, every cage of ``cages`` is
    <= ``limit``: the set {m : cage(m) <= limit} is a union of intervals whose
    ends are breakpoints or roots of piece = limit, so the ends, the midpoints
    between consecutive ends and a point past them all decide it."""
    ends: set[Fraction] = set()
    for c in cages:
        for p in pieces(c):
            ends.add(p.lo)
            if p.hi is not None:
                ends.add(p.hi)
            if p.slope != 0:
                ends.add((limit - p.intercept) / p.slope)
    pos = sorted(e for e in ends if e > 0)
    mids = [(a + b) / 2 for a, b in zip([ZERO, *pos], pos, strict=False)]
    far = (pos[-1] if pos else ZERO) + 1
    return [*sorted({*pos, *mids, far}), None]


def quiet_state_exists(spec: CageSpec, limit: Fraction = ONE) -> bool:
    """Is there a finite state where every cage demands <= ``limit``?

    The premises of ``arbitration.transparency`` (no fault, no demand above
    b_pi, and b_pi <= 1) are satisfiable iff this holds for ``limit`` = 1.
    States: contact puts every metric at 0; otherwise TH and TTC range over
    (0, inf] independently (v_host sets TH, v_lead then sets TTC)."""
    if all(cage_value(c, ZERO) <= limit for c in spec.cages):
        return True
    for metric in Metric:
        group = [c for c in spec.cages if c.metric is metric]
        if group and not any(all(cage_value(c, m) <= limit for c in group)
                             for m in _candidates(group, limit)):
            return False
    return True
