"""The least intrusive repair of a cage spec, as a linear programme (cvxpy).

Given a spec, each cage c (a piecewise-linear map from its metric m >= 0 to a
minimum brake) is replaced by the cage b that brakes *least* among those that

1. are continuous (no jump like the paper's TH cage at 1.6 s),
2. are monotone: non-increasing in m (less headway never brakes less),
3. stay within [0, 1] and brake fully at m = 0 (contact: ``<cage>.full_brake_at_contact``),
4. never brake less than the given cage: b(m) >= c(m) for every m >= 0,
5. optionally (``rss=``) leave the policy alone only where the gap is RSS-safe
   (:mod:`cageverify.analysis.rss`), see below.

Representation
--------------
b is piecewise linear on a knot grid k_0 = 0 < k_1 < ... < k_n = M over the
metric's range (TH [0, 3] s and TTC [0, 4] s by default, every ``knot_step`` =
0.05 s, plus every breakpoint of the given cage, plus the RSS knot), with the
values b_i = b(k_i) as the LP's variables; past M it brakes the given cage's
``above`` value, or 0 if that is negative (b_n = above, so b is continuous
there too). A given ``above`` > 1 cannot be dominated and is an error; one in
(0, 1] is kept, so a TTC cage that brakes at TTC = +inf still does (and the
prover then refutes ``semantics.ttc_opening_gap`` on the repaired spec: no
cage above the given one can avoid it). M is raised to at
least the last breakpoint plus one step, so that c is constant (= above) on
[k_{n-1}, M] and beyond.

Lower bound everywhere, including at jumps
------------------------------------------
Between consecutive knots both b and c are affine (every breakpoint of c is a
knot), so b - c is affine on each open interval (k_i, k_{i+1}) and is >= 0 there
iff it is >= 0 at both ends *in the limit*: b_i >= c(k_i+) and
b_{i+1} >= c(k_{i+1}-). At a knot the value itself is one of its two one-sided
limits (segments are closed on the right), so the exact constraint is

    b_i >= L_i := max(c(k_i-), c(k_i+))        for every knot k_i.

At a jump of c this takes the larger side. For the paper's TH cage, which falls
from c(1.6-) = -0.5 * 1.6 + 1 = 0.2 to c(1.6+) = 0, it gives b(1.6) >= 0.2:
a continuous cage above it is still >= 0.2 at 1.6 and so is positive a little
to the right of 1.6. The infimum of the extra braking over *all* continuous
cages is 0 (ramp down ever more steeply) and is not attained; on the grid the
ramp takes one knot step, costing 0.2 * step / 2 of integrated brake.

Objective
---------
minimise  J(b) = int_0^M (b(m) - c(m)) dm  (+ smoothness * sum of squared slope changes)

The integral of a piecewise-linear b is the trapezoid sum, exact:
int b = sum_i (b_i + b_{i+1}) (k_{i+1} - k_i) / 2; int c is a constant, computed
exactly from the one-sided limits. Without the smoothness term the LP has a
unique solution, the pointwise smallest feasible b (a running maximum of the
lower bounds from the right), so any positive weighting would give the same
cage; the smoothness term (default 0) trades that for fewer kinks.

RSS requirement (TH cages)
--------------------------
"No braking only where gap >= d_RSS": with gap = TH * v_host, a TH cage that
brakes (b > 0) wherever TH < TH* guarantees that every state it leaves alone
has gap >= TH* v_host >= d_RSS(v_host, v_lead), as long as
TH* >= sup_{v_host, v_lead in the domain} d_RSS / v_host.
:func:`cageverify.analysis.rss.required_time_headway` derives that supremum in
closed form (exact); it is finite only if the domain's host speeds are bounded
away from 0 (a stopped host has TH = +inf but d_RSS > 0), so the default
domain here is v_host in [1, 40] m/s, v_lead in [0, 40] m/s. Over several
friction values the largest TH* is taken. TH* is then
rounded up to the knot grid, giving the RSS knot k_r >= TH*, and the LP gets
b_i >= ``min_brake`` (default 0.01) at every knot below k_r: with b monotone and
linear between knots, b > 0 on [0, k_r). The first TH cage of the spec carries
it (one is enough: the applied brake is the max over the cages). Whether the
repaired spec really respects RSS is then *proved*, not assumed:
:func:`repair` runs :func:`cageverify.analysis.rss.cage_vs_rss` on it.

Not done: enlarging the proved closed-loop envelope (``analysis.envelope``) as
an objective; the LP knows nothing of the closed loop.

Output
------
The solver's floats are made exact before writing: each is snapped to the exact
candidate value it is within 1e-7 of (a lower bound L_j, the RSS minimum, 0,
``above``, 1), otherwise rounded *up* to ``digits`` decimals; then the
constraints are enforced exactly (b_i = max(b_i, L_i, RSS minimum), running
maximum from the right for monotonicity, b_0 = 1, b_n = above) and re-checked in
rationals, so rounding can only add braking and the lower bound holds exactly.
Collinear neighbouring pieces are merged, trailing pieces equal to ``above`` are
dropped (the last segment ends where the cage reaches ``above``), and the spec is
written as TOML in the format of ``cageverify/specs/kuutti2021.toml`` (numbers as
exact decimals, or ``"p/q"`` strings where no finite decimal exists), read back
with :func:`cageverify.spec.loads` and checked against the exact values, then
proved with :func:`cageverify.prover.prove`.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import cvxpy as cp
import numpy as np

from cageverify import runtime
from cageverify import spec as specmod
from cageverify.analysis.rss import (
    PAPER_FRICTIONS,
    RssCheck,
    RssParams,
    SpeedDomain,
    cage_vs_rss,
    check_friction,
    required_time_headway,
)
from cageverify.errors import CageverifyError, InputError, InternalError
from cageverify.io import atomic_write_text
from cageverify.prover import ProofReport, prove
from cageverify.prover.engine import DEFAULT_GUARD_S, DEFAULT_RLIMIT, ProofVerdict, format_value
from cageverify.spec import Cage, CageSpec, Metric, Segment

log = logging.getLogger(__name__)

_ZERO, _ONE = Fraction(0), Fraction(1)

#: default metric ranges the knot grid covers [s]
DEFAULT_RANGES: Mapping[Metric, Fraction] = {Metric.TIME_HEADWAY: Fraction(3),
                                              Metric.TIME_TO_COLLISION: Fraction(4)}
DEFAULT_KNOT_STEP = Fraction(1, 20)  # [s]
#: a solver value this close to an exact candidate is taken to be it
SNAP_TOL = 1e-7
MAX_KNOTS = 100_000


class RepairError(InputError):
    """A spec that no cage with the wanted properties can dominate, or bad repair options."""


class SolverError(CageverifyError):
    """The LP solver did not reach an optimal solution (the problem itself was feasible)."""


@dataclass(frozen=True)
class RssRequirement:
    """Ask the repaired TH cage to brake wherever the gap may be closer than RSS allows."""

    params: RssParams = field(default_factory=RssParams)
    #: the largest required headway over these is used (which friction governs depends on the model)
    frictions: tuple[Fraction, ...] = PAPER_FRICTIONS
    #: host speeds must stay away from 0 for a TH cage to express RSS (see the module docstring)
    domain: SpeedDomain = field(default_factory=lambda: SpeedDomain(v_host_min_mps=Fraction(1)))
    min_brake: Fraction = Fraction(1, 100)  # [-] brake demanded below the RSS headway

    def __post_init__(self) -> None:
        mus = tuple(check_friction(m) for m in self.frictions)
        if not mus:
            raise RepairError("repair", "rss.frictions", "give at least one friction value")
        object.__setattr__(self, "frictions", mus)
        mb = Fraction(self.min_brake)
        if not 0 < mb <= 1:
            raise RepairError("repair", "rss.min_brake", f"must be in (0, 1], got {format_value(mb)}")
        object.__setattr__(self, "min_brake", mb)

    def threshold(self) -> tuple[Fraction, Fraction]:
        """(the largest required headway TH* [s], the friction giving it)."""
        best: tuple[Fraction, Fraction] | None = None
        for mu in self.frictions:
            th = required_time_headway(self.params.at(mu), self.domain)
            if th is None:
                raise RepairError("repair", "rss.domain",
                                  f"no time headway meets RSS at mu = {format_value(mu)} when the host may "
                                  f"be stopped (v_host_min_mps = {format_value(self.domain.v_host_min_mps)}): "
                                  "give a positive v_host_min_mps")
            if best is None or th > best[0]:
                best = (th, mu)
        assert best is not None  # frictions is non-empty (checked above)
        return best

    def to_json(self) -> dict[str, Any]:
        return {"params": self.params.to_json(), "frictions": [format_value(m) for m in self.frictions],
                "domain": self.domain.to_json(), "min_brake": format_value(self.min_brake)}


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


@dataclass(frozen=True)
class RepairResult:
    source_name: str
    source_sha256: str
    cages: tuple[CageRepair, ...]
    toml: str  # the repaired spec's text
    spec: CageSpec  # the repaired spec, read back from that text
    path: Path | None  # where it was written, if anywhere
    knot_step: Fraction
    smoothness: float
    rss: RssRequirement | None
    proof: ProofReport | None  # prove(repaired spec), unless verify=False
    rss_checks: tuple[RssCheck, ...]  # cage_vs_rss on the repaired spec, per friction
    seconds: float

    @property
    def proved_in_full(self) -> bool:
        return self.proof is not None and all(r.verdict is ProofVerdict.PROVED for r in self.proof.results)

    def to_json(self) -> dict[str, Any]:
        return {
            "source": {"name": self.source_name, "sha256": self.source_sha256},
            "repaired": {"name": self.spec.name, "sha256": self.spec.sha256,
                         "path": None if self.path is None else str(self.path)},
            "knot_step": format_value(self.knot_step), "smoothness": self.smoothness,
            "rss": None if self.rss is None else self.rss.to_json(),
            "cages": [c.to_json() for c in self.cages],
            "proof": None if self.proof is None else self.proof.to_json(),
            "proved_in_full": self.proved_in_full,
            "rss_checks": [c.to_json() for c in self.rss_checks],
            "seconds": round(self.seconds, 4),
        }


# ---------------------------------------------------------------- exact helpers


def _left(cage: Cage, m: Fraction) -> Fraction:
    """c(m-): segments are closed on the right, so this is the value at m."""
    return runtime.cage_value_exact(cage, m, closed_right=True)


def _right(cage: Cage, m: Fraction) -> Fraction:
    """c(m+)."""
    return runtime.cage_value_exact(cage, m, closed_right=False)


def _ceil_to(x: Fraction, step: Fraction) -> Fraction:
    return -((-x) // step) * step


def _round_up(x: float, digits: int) -> Fraction:
    """The smallest multiple of 10^-digits that is >= x (x a finite float, taken exactly)."""
    q = Fraction(1, 10**digits)
    return _ceil_to(Fraction(x), q)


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


def toml_number(x: Fraction) -> str:
    """Exact TOML text for a rational: an integer, a finite decimal, or a ``"p/q"`` string."""
    if x.denominator == 1:
        return str(x.numerator)
    d, twos, fives = x.denominator, 0, 0
    while d % 2 == 0:
        d //= 2
        twos += 1
    while d % 5 == 0:
        d //= 5
        fives += 1
    if d != 1:
        return f'"{x.numerator}/{x.denominator}"'
    digits = max(twos, fives)
    scaled = abs(x.numerator) * 10**digits // x.denominator  # exact: the denominator divides 10^digits
    text = str(scaled).rjust(digits + 1, "0")
    return ("-" if x < 0 else "") + text[:-digits] + "." + text[-digits:]


def _toml_string(s: str) -> str:
    return json.dumps(s, ensure_ascii=True)  # JSON string escapes are valid TOML basic-string escapes


def _comment(s: str) -> str:
    return s.replace("\r", " ").replace("\n", " ")


# ---------------------------------------------------------------- the LP


def _repair_cage(index: int, cage: Cage, source: str, *, end: Fraction, step: Fraction,
                 smoothness: float, solver: str, digits: int, rss_min: Fraction | None,
                 rss_headway: Fraction | None) -> CageRepair:
    where = f"cage[{index}]"
    if cage.above > 1:
        raise RepairError(source, f"{where}.above",
                          f"brakes {format_value(cage.above)} past its last bound: no cage within [0, 1] "
                          "can brake at least that")
    above = max(cage.above, _ZERO)  # a negative demand is no demand: 0 dominates it
    rss_knot = None if rss_headway is None else _ceil_to(rss_headway, step)
    last = max(cage.bounds)
    end = max(end, _ceil_to(max(last, _ZERO) + step, step), rss_knot or _ZERO)
    end = _ceil_to(end, step)
    if end / step > MAX_KNOTS:
        raise RepairError(source, f"{where}.segments",
                          f"the knot grid up to {cage.metric.value} = {float(end):g} with step "
                          f"{format_value(step)} would have more than {MAX_KNOTS} knots")
    knots = _knots(cage, end, step, rss_knot)
    lower = [max(_left(cage, k), _right(cage, k)) for k in knots]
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
    original_integral = sum(((_right(cage, knots[i]) + _left(cage, knots[i + 1])) / 2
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
        for diff, side in ((values[i] - _left(cage, k), "at"), (values[i] - _right(cage, k), "just right of")):
            if diff > best[0]:
                best = (diff, k, side)
        if i + 1 < n and max(values[i] - _right(cage, k), values[i + 1] - _left(cage, knots[i + 1])) > 0:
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


# ---------------------------------------------------------------- the spec


def render_toml(name: str, description: str, cages: list[CageRepair], header: list[str]) -> str:
    lines = [f"# {_comment(h)}" if h else "#" for h in header]
    lines += [f"name = {_toml_string(name)}", f"description = {_toml_string(description)}", ""]
    for c in cages:
        lines += ["[[cage]]", f"name = {_toml_string(c.name)}", f"metric = {_toml_string(c.metric.value)}",
                  f"above = {toml_number(c.above)}", "segments = ["]
        for s in c.segments:
            lines.append(f"  {{ upto = {toml_number(s.upto)}, slope = {toml_number(s.slope)}, "
                         f"intercept = {toml_number(s.intercept)} }},")
        lines += ["]", ""]
    return "\n".join(lines)


def _check_read_back(repaired: CageSpec, cages: list[CageRepair]) -> None:
    """The written spec evaluates exactly to the repaired values and has no jump at any knot."""
    for c in cages:
        rc = repaired.cage(c.name)
        for k, v in zip(c.knots, c.values, strict=True):
            left, right = _left(rc, k), _right(rc, k)
            if left != v or right != v:
                raise InternalError(f"repaired spec's cage {c.name} gives {left} / {right} at {k}, expected {v}")
        past = c.range_end + 1
        if _left(rc, past) != c.above:
            raise InternalError(f"repaired spec's cage {c.name} does not brake `above` past its range")


def repair(spec: CageSpec, *, rss: RssRequirement | None = None,
           knot_step: Fraction | int | str = DEFAULT_KNOT_STEP,
           ranges: Mapping[Metric, Fraction | int | str] | None = None, smoothness: float = 0.0,
           solver: str = "CLARABEL", digits: int = 6, out: str | Path | None = None,
           name: str | None = None, verify: bool = True, rlimit: int = DEFAULT_RLIMIT,
           guard_s: float = DEFAULT_GUARD_S) -> RepairResult:
    """The least intrusive continuous, monotone cage above each of ``spec``'s cages.

    ``out``: write the repaired spec there (atomically). ``verify``: prove the
    repaired spec (all obligations) and, with ``rss``, run the cage-vs-RSS query
    on it at each friction value, each under a work budget of ``rlimit`` z3
    units (``guard_s``: only the outer wall-clock guard).
    """
    t0 = time.perf_counter()
    try:
        step = Fraction(knot_step)
    except (TypeError, ValueError, ZeroDivisionError):
        raise RepairError("repair", "knot_step", f"{knot_step!r} is not a number") from None
    if step <= 0:
        raise RepairError("repair", "knot_step", f"must be positive, got {format_value(step)}")
    if not (isinstance(smoothness, int | float) and np.isfinite(smoothness) and smoothness >= 0):
        raise RepairError("repair", "smoothness", f"must be a finite number >= 0, got {smoothness!r}")
    if solver not in cp.installed_solvers():
        raise RepairError("repair", "solver",
                          f"{solver!r} is not installed (installed: {', '.join(cp.installed_solvers())})")
    if not isinstance(digits, int) or not 1 <= digits <= 15:
        raise RepairError("repair", "digits", f"must be an integer in [1, 15], got {digits!r}")
    span = dict(DEFAULT_RANGES)
    for metric, value in (ranges or {}).items():
        try:
            end = Fraction(value)
        except (TypeError, ValueError, ZeroDivisionError):
            raise RepairError("repair", f"ranges.{metric.value}", f"{value!r} is not a number") from None
        if end <= 0:
            raise RepairError("repair", f"ranges.{metric.value}", "must be positive")
        span[metric] = end
    if max(span.values()) / step > MAX_KNOTS:
        raise RepairError("repair", "knot_step", f"too fine: more than {MAX_KNOTS} knots")

    rss_headway: Fraction | None = None
    rss_mu: Fraction | None = None
    rss_cage: str | None = None
    if rss is not None:
        th_cages = [c for c in spec.cages if c.metric is Metric.TIME_HEADWAY]
        if not th_cages:
            raise RepairError(spec.source, "cage", "the RSS requirement needs a time_headway cage")
        rss_cage = th_cages[0].name
        rss_headway, rss_mu = rss.threshold()

    repaired: list[CageRepair] = []
    for i, cage in enumerate(spec.cages):
        here = rss is not None and cage.name == rss_cage
        repaired.append(_repair_cage(
            i, cage, spec.source, end=span[cage.metric], step=step, smoothness=float(smoothness),
            solver=solver, digits=digits, rss_min=rss.min_brake if (here and rss is not None) else None,
            rss_headway=rss_headway if here else None))

    new_name = name or f"{spec.name}_repaired"
    what = "continuous, monotone, >= the given cage, full brake at contact"
    if rss is not None and rss_headway is not None and rss_mu is not None:
        what += (f"; {rss_cage} brakes >= {format_value(rss.min_brake)} below TH "
                 f"{float(_ceil_to(rss_headway, step)):g} s >= the RSS headway "
                 f"{float(rss_headway):.4f} s (mu = {format_value(rss_mu)})")
    header = [f"Repaired by cageverify {_version()} from {spec.name!r} ({spec.source}),",
              f"sha256 {spec.sha256}: the least intrusive cage that is {what};",
              f"knot step {format_value(step)} s, objective: integrated extra braking"
              + (f" + {smoothness:g} * squared slope changes." if smoothness > 0 else "."), ""]
    for c in repaired:
        header.append(f"{c.name}: " + (
            f"max extra brake {float(c.max_extra):.6g} {c.max_extra_side} {c.metric.value} "
            f"{float(c.max_extra_at):g}, integrated extra {float(c.extra_integral):.6g} brake*s"
            if c.changed else "unchanged"))
    text = render_toml(new_name, f"least intrusive repair of {spec.name}: {what}", repaired, header)
    path = Path(out) if out is not None else None
    new_spec = specmod.loads(text, str(path) if path is not None else f"<repair of {spec.name}>")
    _check_read_back(new_spec, repaired)
    if path is not None:
        atomic_write_text(path, text)
    proof = prove(new_spec, rlimit=rlimit, guard_s=guard_s) if verify else None
    checks: tuple[RssCheck, ...] = ()
    if verify and rss is not None:
        checks = tuple(cage_vs_rss(new_spec, mu, rss.params, rss.domain, rlimit=rlimit, guard_s=guard_s)
                       for mu in rss.frictions)
    return RepairResult(spec.name, spec.sha256, tuple(repaired), text, new_spec, path, step,
                        float(smoothness), rss, proof, checks, time.perf_counter() - t0)


def _version() -> str:
    from cageverify import __version__

    return __version__


# ---------------------------------------------------------------- rendering


def _show(x: Fraction) -> str:
    exact = format_value(x)
    return exact if len(exact) <= 10 else f"{float(x):.6g}"


def render(result: RepairResult) -> str:
    """Plain-text report of a repair for the CLI."""
    lines = [f"repair: {result.source_name} -> {result.spec.name}"
             + (f" ({result.path})" if result.path is not None else ""),
             f"knot step {_show(result.knot_step)} s; objective: integrated extra braking"
             + (f" + {result.smoothness:g} x smoothness" if result.smoothness > 0 else "")]
    if result.rss is not None:
        r = result.rss
        d = r.domain
        lines.append(f"RSS: frictions {', '.join(format_value(m) for m in r.frictions)}; v_host in "
                     f"[{_show(d.v_host_min_mps)}, {_show(d.v_host_max_mps)}], v_lead in "
                     f"[{_show(d.v_lead_min_mps)}, {_show(d.v_lead_max_mps)}] m/s; brake >= "
                     f"{_show(r.min_brake)} below the RSS headway")
    for c in result.cages:
        lines.append("")
        lines.append(f"{c.name} ({c.metric.value}, knots over [0, {_show(c.range_end)}]): "
                     + ("changed" if c.changed else "unchanged") + f", LP {c.solver_status} in "
                     f"{c.solve_seconds:.3f} s")
        if c.rss_headway_s is not None and c.rss_knot_s is not None:
            lines.append(f"  RSS headway TH* = {float(c.rss_headway_s):.4f} s ({format_value(c.rss_headway_s)}), "
                         f"brakes until the knot {_show(c.rss_knot_s)} s")
        if c.changed:
            regions = ", ".join(f"({_show(a)}, {_show(b)})" for a, b in c.regions)
            lines.append(f"  max extra brake {_show(c.max_extra)} {c.max_extra_side} {_show(c.max_extra_at)} s")
            lines.append(f"  integrated extra brake {_show(c.extra_integral)} brake*s "
                         f"(original {_show(c.original_integral)} over the range; LP said "
                         f"{c.solver_objective:.6g}); extra braking on {regions}")
        lines.append("  segments: " + "; ".join(
            f"<= {_show(s.upto)}: {_show(s.slope)} m + {_show(s.intercept)}" for s in c.segments)
            + f"; above: {_show(c.above)}")
    if result.proof is not None:
        cnt = result.proof.counts()
        lines.append("")
        lines.append(f"prove(repaired): {cnt['proved']} proved, {cnt['refuted']} refuted, "
                     f"{cnt['unknown']} unknown, {cnt['error']} errors"
                     + (" -- proved in full" if result.proved_in_full else ""))
        for res in result.proof.results:
            if res.verdict is not ProofVerdict.PROVED:
                lines.append(f"  {res.id}: {res.verdict.value} {res.reason or ''}".rstrip())
    for chk in result.rss_checks:
        lines.append(f"cage vs RSS at mu = {format_value(chk.friction)}: {chk.verdict.value}"
                     + (f" ({chk.result.reason})" if chk.result.reason else ""))
    return "\n".join(lines) + "\n"


__all__ = [
    "DEFAULT_KNOT_STEP", "DEFAULT_RANGES", "CageRepair", "RepairError", "RepairResult",
    "RssRequirement", "SolverError", "render", "render_toml", "repair", "toml_number",
]
