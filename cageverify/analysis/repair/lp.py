"""One cage's least intrusive repair, as a linear programme (cvxpy): the knot grid, the
LP, and its solution made exact and re-checked in rationals (docs/repair.md)."""

from __future__ import annotations

import time
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import cvxpy as cp
import numpy as np

from cageverify import runtime
from cageverify.errors import CageverifyError, InputError, InternalError
from cageverify.prover.engine import format_value
from cageverify.spec import Cage, Metric, Segment

_ZERO, _ONE = Fraction(0), Fraction(1)

#: a solver value this close to an exact candidate is taken to be it
SNAP_TOL = 1e-7
MAX_KNOTS = 100_000


class RepairError(InputError):
    """A spec that no cage with the wanted properties can dominate, or bad repair options."""


class SolverError(CageverifyError):
    """The LP solver did not reach an optimal solution (the problem itself was feasible)."""


@dataclass(frozen=True)
class CageRepair:
    """What became of one cage."""

    name: str
    metric: Metric
    knots: tuple[Fraction, ...]
    values: tuple[Fraction, ...]  # b at each knot, exact
    lower: tuple[Fraction, ...]  # L_i = max of the given cage's one-sided limits at each knot
    range_end: Fraction  # M: past it the cage brakes `above`
    segments: tuple[Segment, ...]
    above: Fraction
    original_integral: Fraction  # int_0^M c
    extra_integral: Fraction  # int_0^M (b - c), exact
    max_extra: Fraction  # sup (b - c)
    max_extra_at: Fraction
    max_extra_side: str  # "at", "just right of" or "just left of" max_extra_at
    regions: tuple[tuple[Fraction, Fraction], ...]  # where b > c
    solver_status: str
    solver_objective: float  # the LP's int (b - c), floats
    solve_seconds: float
    rss_headway_s: Fraction | None = None  # TH* (exact) where the RSS requirement applies
    rss_knot_s: Fraction | None = None  # the knot >= TH* from which the cage may stop braking

    @property
    def changed(self) -> bool:
        return self.max_extra > 0

    def to_json(self) -> dict[str, Any]:
        return {
            "name": self.name, "metric": self.metric.value, "changed": self.changed,
            "range_end": format_value(self.range_end), "knots": len(self.knots),
            "segments": [{"upto": format_value(s.upto), "slope": format_value(s.slope),
                          "intercept": format_value(s.intercept)} for s in self.segments],
            "above": format_value(self.above),
            "original_integral": format_value(self.original_integral),
            "extra_integral": format_value(self.extra_integral),
            "extra_integral_float": float(self.extra_integral),
            "max_extra": format_value(self.max_extra), "max_extra_float": float(self.max_extra),
            "max_extra_at": format_value(self.max_extra_at), "max_extra_side": self.max_extra_side,
            "regions": [[format_value(a), format_value(b)] for a, b in self.regions],
            "solver_status": self.solver_status, "solver_objective": self.solver_objective,
            "solve_seconds": round(self.solve_seconds, 4),
            "rss_headway_s": None if self.rss_headway_s is None else format_value(self.rss_headway_s),
            "rss_knot_s": None if self.rss_knot_s is None else format_value(self.rss_knot_s),
        }


# ---------------------------------------------------------------- exact helpers


def left_limit(cage: Cage, m: Fraction) -> Fraction:
    """c(m-): segments are closed on the right, so this is the value at m."""
    return runtime.cage_value_exact(cage, m, closed_right=True)


def right_limit(cage: Cage, m: Fraction) -> Fraction:
    """c(m+)."""
    return runtime.cage_value_exact(cage, m, closed_right=False)


def ceil_to_step(x: Fraction, step: Fraction) -> Fraction:
    """The smallest multiple of ``step`` that is >= x."""
    return -((-x) // step) * step


def _round_up(x: float, digits: int) -> Fraction:
    """The smallest multiple of 10^-digits that is >= x (x a finite float, taken exactly)."""
    q = Fraction(1, 10**digits)
    return ceil_to_step(Fraction(x), q)


def _knots(cage: Cage, end: Fraction, step: Fraction, extra: Fraction | None) -> list[Fraction]:
    n = int(end / step)
    pts = {step * i for i in range(n + 1)} | {end}
    pts |= {b for b in cage.bounds if 0 < b < end}
    if extra is not None and 0 < extra < end:
        pts.add(extra)
    return sorted(pts)


def _segments(knots: list[Fraction], values: list[Fraction], above: Fraction) -> tuple[Segment, ...]:
    """Pieces (k_i, k_{i+1}] of the interpolant, collinear ones merged, trailing `above` dropped."""
    pieces: list[Segment] = []
    for i in range(len(knots) - 1):
        slope = (values[i + 1] - values[i]) / (knots[i + 1] - knots[i])
        seg = Segment(upto=knots[i + 1], slope=slope, intercept=values[i] - slope * knots[i])
        if pieces and pieces[-1].slope == seg.slope and pieces[-1].intercept == seg.intercept:
            pieces[-1] = seg  # same line: extend the previous piece
        else:
            pieces.append(seg)
    while len(pieces) > 1 and pieces[-1].slope == 0 and pieces[-1].intercept == above:
        pieces.pop()
    return tuple(pieces)


# ---------------------------------------------------------------- the LP


def repair_cage(index: int, cage: Cage, source: str, *, end: Fraction, step: Fraction,
                 smoothness: float, solver: str, digits: int, rss_min: Fraction | None,
                 rss_headway: Fraction | None) -> CageRepair:
    """The least intrusive continuous, monotone cage above ``cage`` (cage ``index`` of the spec
    ``source``), on knots every ``step`` up to ``end``; ``rss_min``: the brake it must demand below
    the RSS headway ``rss_headway``."""
    where = f"cage[{index}]"
    if cage.above > 1:
        raise RepairError(source, f"{where}.above",
                          f"brakes {format_value(cage.above)} past its last bound: no cage within [0, 1] "
                          "can brake at least that")
    above = max(cage.above, _ZERO)  # a negative demand is no demand: 0 dominates it
    rss_knot = None if rss_headway is None else ceil_to_step(rss_headway, step)
    last = max(cage.bounds)
    end = max(end, ceil_to_step(max(last, _ZERO) + step, step), rss_knot or _ZERO)
    end = ceil_to_step(end, step)
    if end / step > MAX_KNOTS:
        raise RepairError(source, f"{where}.segments",
                          f"the knot grid up to {cage.metric.value} = {float(end):g} with step "
                          f"{format_value(step)} would have more than {MAX_KNOTS} knots")
    knots = _knots(cage, end, step, rss_knot)
    lower = [max(left_limit(cage, k), right_limit(cage, k)) for k in knots]
    for k, lo in zip(knots, lower, strict=True):
        if lo > 1:
            raise RepairError(source, f"{where}.segments",
                              f"brakes {format_value(lo)} > 1 at {cage.metric.value} = {format_value(k)}: "
                              "no cage within [0, 1] can brake at least that")
    need = [rss_min if (rss_min is not None and rss_knot is not None and k < rss_knot) else _ZERO
            for k in knots]
    floor_ = [max(lo, nd, _ZERO) for lo, nd in zip(lower, need, strict=True)]
    n = len(knots)
    dk = np.array([float(knots[i + 1] - knots[i]) for i in range(n - 1)])

    # data
    weights = np.zeros(n)  # trapezoid weights: int b = weights @ b, exactly for piecewise-linear b
    weights[:-1] += dk / 2
    weights[1:] += dk / 2
    original_integral = sum(((right_limit(cage, knots[i]) + left_limit(cage, knots[i + 1])) / 2
                             * (knots[i + 1] - knots[i]) for i in range(n - 1)), _ZERO)
    lb = np.array([float(x) for x in floor_])
    # variables
    b = cp.Variable(n, name=f"b_{cage.name}")
    # objective: integrated extra braking (+ smoothness: squared changes of slope)
    extra = weights @ b - float(original_integral)
    if smoothness > 0 and n > 2:
        slopes = cp.multiply(1 / dk, cp.diff(b))
        objective = cp.Minimize(extra + smoothness * cp.sum_squares(cp.diff(slopes)))
    else:
        objective = cp.Minimize(extra)
    # constraints
    constraints = [
        b >= lb,  # lower bound (one-sided limits), RSS minimum below the RSS knot, b >= 0
        b <= 1,
        b[0] == 1,  # full braking at contact
        b[1:] <= b[:-1],  # monotone: non-increasing in the metric
        b[n - 1] == float(above),  # continuous into `above` past the range
    ]
    # problem, solve
    problem = cp.Problem(objective, constraints)
    t0 = time.perf_counter()
    try:
        problem.solve(solver=solver)
    except cp.error.SolverError as err:
        raise SolverError(f"{source}: {where}: solver {solver} failed: {err}") from None
    seconds = time.perf_counter() - t0
    # read back, after checking the status
    if problem.status != cp.OPTIMAL:
        raise SolverError(f"{source}: {where}: solver {solver} ended with status {problem.status!r}, "
                          "not optimal (the LP is feasible, so this is a numerical failure)")
    raw = np.asarray(b.value, dtype=np.float64)
    values = _exactify(raw, floor_, above, digits)
    _check_exact(knots, values, floor_, above, where)
    segs = _segments(knots, values, above)

    # what changed, exactly
    extra_integral = sum(((values[i] + values[i + 1]) / 2 * (knots[i + 1] - knots[i])
                          for i in range(n - 1)), _ZERO) - original_integral
    best = (_ZERO, knots[0], "at")
    regions: list[tuple[Fraction, Fraction]] = []
    for i, k in enumerate(knots):
        for diff, side in ((values[i] - left_limit(cage, k), "at"), (values[i] - right_limit(cage, k), "just right of")):
            if diff > best[0]:
                best = (diff, k, side)
        if i + 1 < n and max(values[i] - right_limit(cage, k), values[i + 1] - left_limit(cage, knots[i + 1])) > 0:
            if regions and regions[-1][1] == k:
                regions[-1] = (regions[-1][0], knots[i + 1])
            else:
                regions.append((k, knots[i + 1]))
    return CageRepair(
        name=cage.name, metric=cage.metric, knots=tuple(knots), values=tuple(values),
        lower=tuple(lower), range_end=end, segments=segs, above=above,
        original_integral=original_integral, extra_integral=extra_integral,
        max_extra=best[0], max_extra_at=best[1], max_extra_side=best[2], regions=tuple(regions),
        solver_status=str(problem.status), solver_objective=float(extra.value), solve_seconds=seconds,
        rss_headway_s=rss_headway, rss_knot_s=rss_knot)


def _exactify(raw: np.ndarray, floor_: list[Fraction], above: Fraction, digits: int) -> list[Fraction]:
    """Exact values from the solver's floats: snap or round up, then enforce the constraints."""
    candidates = sorted(set(floor_) | {_ZERO, _ONE, above})
    out: list[Fraction] = []
    for v in raw:
        if not np.isfinite(v):
            raise InternalError(f"the LP solver returned a non-finite value {v!r}")
        snapped = next((c for c in candidates if abs(float(c) - v) <= SNAP_TOL), None)
        out.append(snapped if snapped is not None else _round_up(float(v), digits))
    n = len(out)
    out = [min(max(x, lo), _ONE) for x, lo in zip(out, floor_, strict=True)]
    out[0], out[-1] = _ONE, above
    for i in range(n - 2, -1, -1):  # running maximum from the right: non-increasing
        out[i] = max(out[i], out[i + 1])
    return out


def _check_exact(knots: list[Fraction], values: list[Fraction], floor_: list[Fraction],
                 above: Fraction, where: str) -> None:
    """Every constraint of the LP, in rationals (a failure is a bug in this module)."""
    problems = []
    if values[0] != 1:
        problems.append("b(0) != 1")
    if values[-1] != above:
        problems.append("b(M) != above")
    for k, v, lo in zip(knots, values, floor_, strict=True):
        if not (lo <= v <= 1 and v >= 0):
            problems.append(f"b({k}) = {v} outside [{lo}, 1]")
    for i in range(len(values) - 1):
        if values[i + 1] > values[i]:
            problems.append(f"b rises between {knots[i]} and {knots[i + 1]}")
    if problems:
        raise InternalError(f"repair {where}: exact check failed: {'; '.join(problems[:3])}")


__all__ = ["MAX_KNOTS", "SNAP_TOL", "CageRepair", "RepairError", "SolverError", "ceil_to_step", "left_limit",
           "repair_cage", "right_limit"]
