"""The catalogue of proof obligations of a cage spec.

Each obligation pairs a *statement*, written here directly in z3 (what a
safety engineer wants to hold), with the *implementation*, obtained by
evaluating :mod:`cageverify.rules` under :class:`~cageverify.ops.Z3Ops` (what
runs). The statement never reuses the implementation's code.

Domain of a metric: ``[0, +inf]``, with +inf a separate boolean flag, because
by the semantics of :mod:`cageverify.rules` TH and TTC are never negative.
Physical states: gap, host and lead speed range over all finite reals, the
policy action over all reals (the arbiter saturates it), the fault flag is a
free boolean.

=================================  ==========================================================
id                                 statement
=================================  ==========================================================
<cage>.range                       0 <= brake <= 1 for every metric value
<cage>.monotone                    m1 <= m2 implies brake(m1) >= brake(m2)
<cage>.continuity                  no jump: left and right limits agree at every point
<cage>.full_brake_at_contact       gap <= 0 gives brake 1
arbitration.dominance              applied brake >= every cage's demand and >= b_pi
arbitration.minimality             applied brake = max(b_pi, every demand)
arbitration.transparency           no demand above b_pi, no fault: the policy's command passes
arbitration.exclusive_pedals       never throttle > 0 and brake > 0 together
arbitration.fail_safe              a fault gives brake 1, throttle 0
semantics.ttc_opening_gap          gap > 0 and closing speed <= 0: no TTC cage brakes
semantics.risk_monotone            less gap or more host speed never gives less braking
=================================  ==========================================================
"""

from __future__ import annotations

import math
from collections.abc import Callable
from fractions import Fraction
from typing import Any

import numpy as np
import z3

from cageverify import rules, runtime
from cageverify.ops import NumpyOps, Z3Ops
from cageverify.prover.engine import Counterexample, Query, QueryBuilder
from cageverify.spec import Cage, CageSpec, Metric

#: Replay: the exact evaluation (the rules under ExactOps) must confirm the
#: violation at the rational counterexample, otherwise the z3 encoding and the
#: rules disagree: an internal error. The runtime's numpy evaluator, fed the
#: counterexample rounded to float64, must then agree with the exact evaluation
#: of that same float input within float rounding (a derived metric may round
#: across a breakpoint, and then takes the neighbouring segment); anything else
#: is an internal error. Whether the float state still violates the property is
#: not required: a violation can be narrower than an ulp.
#: |numpy - exact| allowed when replaying a counterexample in float64: a few
#: ulps of the values involved (the counterexample is rounded to float64 once
#: and then goes through a handful of correctly rounded operations)
REPLAY_RTOL = 1e-12
REPLAY_ATOL = 1e-12

_Z3 = Z3Ops()
_ZERO, _ONE = z3.RealVal(0), z3.RealVal(1)


def _z3_max(a: z3.ArithRef, b: z3.ArithRef) -> z3.ArithRef:
    return z3.If(a >= b, a, b)


def _metric(qb: QueryBuilder, name: str) -> tuple[rules.MetricValue[Any, Any], list[z3.BoolRef]]:
    """A metric in [0, +inf]: a real and an infinity flag (the real pinned to 0 then)."""
    value, inf = qb.real(name), qb.bool(f"{name}.inf")
    return rules.MetricValue(value, inf), [value >= 0, z3.Implies(inf, value == 0)]


def _close(a: float, b: Fraction, slack: float = 0.0) -> bool:
    return math.isfinite(a) and abs(a - float(b)) <= REPLAY_ATOL + REPLAY_RTOL * abs(float(b)) + slack


def _cage_slack(cage: Cage, m: Fraction | None) -> float:
    """Float error of a cage value at metric m: a few ulps of slope * m and of the
    intercepts (a steep segment magnifies the rounding of m itself)."""
    if m is None:
        return 0.0
    big = max(max(abs(s.slope) * abs(m) + abs(s.intercept) for s in cage.segments), abs(cage.above))
    return 8 * 2.0**-52 * float(big)


def _state_slack(spec: CageSpec, ev: rules.Evaluation[Any, bool]) -> float:
    """The largest cage slack at the exact metrics of an exactly evaluated state."""
    out = 0.0
    for c in spec.cages:
        mv = ev.metrics[c.metric]
        out = max(out, _cage_slack(c, None if mv.infinite else Fraction(mv.value)))
    return out


def _bound_or_inf(x: Any) -> float:
    return math.inf if x is None else float(x)


def _np_cage(cage: Cage, m: Fraction | None, *, closed_right: bool = True, nudge: bool = False) -> float:
    """The cage's brake computed by the runtime's numpy evaluator at a metric
    value rounded to float64 (``nudge``: the next float above, for a right limit)."""
    ops = NumpyOps(np.float64)
    x = np.array([_bound_or_inf(m)])
    if nudge:
        x = np.nextafter(x, np.inf)
    with np.errstate(all="ignore"):
        mv = rules.MetricValue(np.where(np.isinf(x), 0.0, x), np.isinf(x))
        out = rules.segment_brake(ops, cage, mv, closed_right=closed_right)
    return float(np.broadcast_to(out, (1,))[0])


def _exact_cage(cage: Cage, m: Fraction | None) -> Fraction:
    return runtime.cage_value_exact(cage, m)


def _segment_mismatch(cage: Cage, m_exact: Fraction | None, m_float: float) -> bool:
    """Whether float evaluation (float metric against float bounds) picks another
    segment than exact evaluation (exact metric against exact bounds): rounding
    of the metric or of a bound moved it across a breakpoint."""
    for b in cage.bounds:
        exact_side = m_exact is not None and m_exact <= b
        float_side = m_float <= float(b)
        if exact_side != float_side:
            return True
    return False


def _np_matches_cage(cage: Cage, m: Fraction | None) -> str | None:
    """numpy's brake at float64(m) equals the exact brake at m, to rounding, unless
    rounding legitimately moved the metric across a breakpoint."""
    got, want = _np_cage(cage, m), _exact_cage(cage, m)
    if _close(got, want, _cage_slack(cage, m)) or _segment_mismatch(cage, m, _bound_or_inf(m)):
        return None
    return f"numpy brake {got!r} at metric {_bound_or_inf(m)!r} differs from the exact {want}"


def _np_matches_state(spec: CageSpec, g: Any, v: Any, w: Any) -> str | None:
    """numpy's cage demands at the float64-rounded state equal the exact ones at the
    rational state, to rounding, unless the rounded metric crossed a breakpoint."""
    ev = runtime.evaluate_exact(spec, g, v, w, 0)
    res = _np_eval(spec, g, v, w, 0)
    float_metric = {Metric.TIME_HEADWAY: float(res.time_headway_s[0]),
                    Metric.TIME_TO_COLLISION: float(res.time_to_collision_s[0])}
    for c in spec.cages:
        got, want = float(res.cage_brake[c.name][0]), Fraction(ev.cage_brakes[c.name])
        mv = ev.metrics[c.metric]
        m_exact = None if mv.infinite else Fraction(mv.value)
        if _close(got, want, _state_slack(spec, ev)) or _segment_mismatch(c, m_exact, float_metric[c.metric]):
            continue
        return f"numpy brake {got!r} of {c.name} differs from the exact {want}"
    return None


# ------------------------------------------------------------- per cage


def cage_range(cage: Cage) -> Query:
    qb = QueryBuilder()
    m, dom = _metric(qb, f"{cage.name}.metric")
    brake = rules.segment_brake(_Z3, cage, m)

    def replay(cex: Counterexample) -> str | None:
        mv = cex[f"{cage.name}.metric"]
        assert not isinstance(mv, bool)
        exact = _exact_cage(cage, mv)
        if 0 <= exact <= 1:
            return f"exact brake {exact} at metric {mv} is within [0, 1]"
        why = _np_matches_cage(cage, mv)
        if why:
            return why
        cex["brake"] = exact
        return None

    return Query(f"{cage.name}.range", f"{cage.name}: 0 <= brake <= 1 for every {cage.metric.value} in [0, inf]",
                 qb, dom, z3.And(brake >= 0, brake <= 1),
                 {f"{cage.name}.metric": m.value, f"{cage.name}.metric.inf": m.infinite},
                 replay, {f"{cage.name}.metric": f"{cage.name}.metric.inf"})


def cage_monotone(cage: Cage) -> Query:
    qb = QueryBuilder()
    lo, dom_lo = _metric(qb, f"{cage.name}.metric@lo")
    hi, dom_hi = _metric(qb, f"{cage.name}.metric@hi")
    # lo <= hi on [0, inf]: lo infinite forces hi infinite; both finite compare as reals
    order = [z3.Implies(lo.infinite, hi.infinite),
             z3.Implies(z3.And(z3.Not(lo.infinite), z3.Not(hi.infinite)), lo.value <= hi.value)]
    b_lo = rules.segment_brake(_Z3, cage, lo)
    b_hi = rules.segment_brake(_Z3, cage, hi)

    def replay(cex: Counterexample) -> str | None:
        mlo, mhi = cex[f"{cage.name}.metric@lo"], cex[f"{cage.name}.metric@hi"]
        assert not isinstance(mlo, bool) and not isinstance(mhi, bool)
        if (mlo is None and mhi is not None) or (mlo is not None and mhi is not None and mlo > mhi):
            return "counterexample violates lo <= hi"
        elo, ehi = _exact_cage(cage, mlo), _exact_cage(cage, mhi)
        if elo >= ehi:
            return f"exact brakes {elo} >= {ehi}: no decrease"
        why = _np_matches_cage(cage, mlo) or _np_matches_cage(cage, mhi)
        if why:
            return why
        cex["brake@lo"], cex["brake@hi"] = elo, ehi
        return None

    return Query(f"{cage.name}.monotone",
                 f"{cage.name}: brake never decreases as {cage.metric.value} decreases",
                 qb, dom_lo + dom_hi + order, b_lo >= b_hi,
                 {f"{cage.name}.metric@lo": lo.value, f"{cage.name}.metric@lo.inf": lo.infinite,
                  f"{cage.name}.metric@hi": hi.value, f"{cage.name}.metric@hi.inf": hi.infinite},
                 replay, {f"{cage.name}.metric@lo": f"{cage.name}.metric@lo.inf",
                          f"{cage.name}.metric@hi": f"{cage.name}.metric@hi.inf"})


def cage_continuity(cage: Cage) -> Query:
    """Each piece is affine, so the cage is continuous on [0, inf) iff at every
    point the value with breakpoints closed on the right (the left limit)
    equals the value with them closed on the left (the right limit)."""
    qb = QueryBuilder()
    x = qb.real(f"{cage.name}.metric")
    finite = rules.MetricValue(x, z3.BoolVal(False))
    left = rules.segment_brake(_Z3, cage, finite, closed_right=True)
    right = rules.segment_brake(_Z3, cage, finite, closed_right=False)

    def replay(cex: Counterexample) -> str | None:
        p = cex[f"{cage.name}.metric"]
        assert isinstance(p, Fraction)
        el = runtime.cage_value_exact(cage, p, closed_right=True)
        er = runtime.cage_value_exact(cage, p, closed_right=False)
        if el == er:
            return f"exact one-sided values agree ({el}) at {p}"
        if p not in cage.bounds:
            return f"{p} is not a breakpoint of the cage"
        # numpy at the breakpoint and at the next float above it: the jump is there
        nl, nr = _np_cage(cage, p), _np_cage(cage, p, nudge=True)
        slack = max(abs(float(s.slope)) for s in cage.segments) * 1e-12
        if not (abs(nl - float(el)) <= REPLAY_ATOL + slack and abs(nr - float(er)) <= REPLAY_ATOL + slack):
            return f"numpy one-sided values {nl!r}, {nr!r} differ from exact {el}, {er}"
        cex["left"], cex["right"] = el, er
        return None

    return Query(f"{cage.name}.continuity",
                 f"{cage.name}: no jump in the brake at any {cage.metric.value} in [0, inf)",
                 qb, [x >= 0], left == right, {f"{cage.name}.metric": x}, replay)


def _state(qb: QueryBuilder, suffix: str = "") -> tuple[z3.ArithRef, z3.ArithRef, z3.ArithRef]:
    return qb.real(f"gap_m{suffix}"), qb.real(f"v_host_mps{suffix}"), qb.real(f"v_lead_mps{suffix}")


def _np_eval(spec: CageSpec, gap: Any, vh: Any, vl: Any, a: Any) -> runtime.CageResult:
    return runtime.evaluate(spec, [_bound_or_inf(gap)], [_bound_or_inf(vh)], [_bound_or_inf(vl)], [_bound_or_inf(a)])


def cage_full_brake_at_contact(spec: CageSpec, cage: Cage) -> Query:
    qb = QueryBuilder()
    gap, vh, vl = _state(qb)
    ms = rules.metrics(_Z3, gap, vh, vl)
    brake = rules.cage_brake(_Z3, cage, ms[cage.metric])

    def replay(cex: Counterexample) -> str | None:
        g, v, w = cex["gap_m"], cex["v_host_mps"], cex["v_lead_mps"]
        ev = runtime.evaluate_exact(spec, g, v, w, 0)
        exact = Fraction(ev.cage_brakes[cage.name])
        if exact == 1:
            return "exact brake at contact is 1"
        why = _np_matches_state(spec, g, v, w)
        if why:
            return why
        cex["brake"] = exact
        return None

    return Query(f"{cage.name}.full_brake_at_contact",
                 f"{cage.name}: full braking (1) at contact, gap <= 0 ({cage.metric.value} = 0)",
                 qb, [gap <= 0], brake == 1,
                 {"gap_m": gap, "v_host_mps": vh, "v_lead_mps": vl}, replay)


# ------------------------------------------------------------- arbitration


def _arbitration_query(spec: CageSpec, oid: str, description: str,
                       statement: Callable[[rules.Evaluation[Any, Any], z3.ArithRef, z3.ArithRef],
                                           tuple[list[z3.BoolRef], z3.BoolRef]],
                       check: Callable[[runtime.CageResult, Fraction, bool], str | None]) -> Query:
    """An obligation over one physical state, a policy action and a fault flag.

    ``statement(evaluation, action, b_pi)`` gives extra premises and the
    conclusion; ``check(numpy result, action, fault)`` says whether the numpy
    runtime at the counterexample violates it too (None) or not.
    """
    qb = QueryBuilder()
    gap, vh, vl = _state(qb)
    action, fault = qb.real("action"), qb.bool("fault")
    ev = rules.evaluate(_Z3, spec, gap, vh, vl, action, fault)
    sat_a = z3.If(action >= 1, _ONE, z3.If(action <= -1, -_ONE, action))  # the statement's own saturation
    b_pi = _z3_max(-sat_a, _ZERO)
    extra, conclusion = statement(ev, sat_a, b_pi)
    witnesses: dict[str, z3.ExprRef] = {"gap_m": gap, "v_host_mps": vh, "v_lead_mps": vl,
                                        "action": action, "fault": fault}

    def replay(cex: Counterexample) -> str | None:
        g, v, w, a, f = (cex[k] for k in ("gap_m", "v_host_mps", "v_lead_mps", "action", "fault"))
        assert isinstance(a, Fraction) and isinstance(f, bool)
        if f:  # a fault is a non-finite input at run time: feed the runtime a NaN gap
            res = runtime.evaluate(spec, [math.nan], [_bound_or_inf(v)], [_bound_or_inf(w)], [_bound_or_inf(a)])
        else:
            res = _np_eval(spec, g, v, w, a)
        why = check(res, a, f)
        return None if why is None else f"numpy runtime does not violate it: {why}"

    return Query(oid, description, qb, extra, conclusion, witnesses, replay)


def _numpy_values(res: runtime.CageResult) -> dict[str, float]:
    out = {k: float(getattr(res, k)[0]) for k in ("demand", "throttle", "brake", "action")}
    out.update({f"cage:{k}": float(v[0]) for k, v in res.cage_brake.items()})
    return out


def _sat(a: Fraction) -> float:
    return float(min(max(a, Fraction(-1)), Fraction(1)))


def arbitration_dominance(spec: CageSpec) -> Query:
    def statement(ev: rules.Evaluation[Any, Any], a: z3.ArithRef, b_pi: z3.ArithRef) -> tuple[list[z3.BoolRef], z3.BoolRef]:
        brake = ev.arbitration.brake
        return [], z3.And(brake >= b_pi, *[brake >= b for b in ev.cage_brakes.values()])

    def check(res: runtime.CageResult, a: Fraction, fault: bool) -> str | None:
        r = _numpy_values(res)
        b_pi = max(-_sat(a), 0.0)
        ok = r["brake"] >= b_pi and all(r["brake"] >= r[f"cage:{c.name}"] for c in spec.cages)
        return "brake dominates" if ok else None

    return _arbitration_query(spec, "arbitration.dominance",
                              "applied brake >= every cage's demand and >= the policy's brake",
                              statement, check)


def arbitration_minimality(spec: CageSpec) -> Query:
    def statement(ev: rules.Evaluation[Any, Any], a: z3.ArithRef, b_pi: z3.ArithRef) -> tuple[list[z3.BoolRef], z3.BoolRef]:
        largest = b_pi
        for b in ev.cage_brakes.values():
            largest = _z3_max(largest, b)
        return [], ev.arbitration.brake == largest

    def check(res: runtime.CageResult, a: Fraction, fault: bool) -> str | None:
        r = _numpy_values(res)
        largest = max([max(-_sat(a), 0.0)] + [r[f"cage:{c.name}"] for c in spec.cages])
        return "brake is the largest demand" if r["brake"] == largest else None

    return _arbitration_query(spec, "arbitration.minimality",
                              "applied brake is exactly the largest of the demands and b_pi",
                              statement, check)


def arbitration_transparency(spec: CageSpec) -> Query:
    def statement(ev: rules.Evaluation[Any, Any], a: z3.ArithRef, b_pi: z3.ArithRef) -> tuple[list[z3.BoolRef], z3.BoolRef]:
        arb = ev.arbitration
        quiet = [z3.Not(ev.fault)] + [b <= b_pi for b in ev.cage_brakes.values()]
        passes = z3.And(arb.action == a, arb.throttle == _z3_max(a, _ZERO),
                        arb.brake == b_pi, z3.Not(arb.intervened))
        return quiet, passes

    def check(res: runtime.CageResult, a: Fraction, fault: bool) -> str | None:
        r = _numpy_values(res)
        x = _sat(a)
        same = r["action"] == x and r["throttle"] == max(x, 0.0) and r["brake"] == max(-x, 0.0)
        return "policy command passes through" if same and not bool(res.intervened[0]) else None

    return _arbitration_query(spec, "arbitration.transparency",
                              "with no fault and no demand above b_pi, the policy's command passes unchanged",
                              statement, check)


def arbitration_exclusive_pedals(spec: CageSpec) -> Query:
    def statement(ev: rules.Evaluation[Any, Any], a: z3.ArithRef, b_pi: z3.ArithRef) -> tuple[list[z3.BoolRef], z3.BoolRef]:
        arb = ev.arbitration
        return [], z3.Not(z3.And(arb.throttle > 0, arb.brake > 0))

    def check(res: runtime.CageResult, a: Fraction, fault: bool) -> str | None:
        r = _numpy_values(res)
        return "pedals exclusive" if not (r["throttle"] > 0 and r["brake"] > 0) else None

    return _arbitration_query(spec, "arbitration.exclusive_pedals",
                              "never throttle and brake together", statement, check)


def arbitration_fail_safe(spec: CageSpec) -> Query:
    def statement(ev: rules.Evaluation[Any, Any], a: z3.ArithRef, b_pi: z3.ArithRef) -> tuple[list[z3.BoolRef], z3.BoolRef]:
        arb = ev.arbitration
        return [ev.fault], z3.And(arb.brake == 1, arb.throttle == 0)

    def check(res: runtime.CageResult, a: Fraction, fault: bool) -> str | None:
        r = _numpy_values(res)
        return "full braking on fault" if r["brake"] == 1.0 and r["throttle"] == 0.0 else None

    return _arbitration_query(spec, "arbitration.fail_safe",
                              "a fault (non-finite input) gives brake 1 and throttle 0", statement, check)


# ------------------------------------------------------------- semantics


def semantics_ttc_opening_gap(spec: CageSpec) -> Query:
    qb = QueryBuilder()
    gap, vh, vl = _state(qb)
    ms = rules.metrics(_Z3, gap, vh, vl)
    ttc_cages = [c for c in spec.cages if c.metric is Metric.TIME_TO_COLLISION]
    brakes = {c.name: rules.cage_brake(_Z3, c, ms[Metric.TIME_TO_COLLISION]) for c in ttc_cages}

    def replay(cex: Counterexample) -> str | None:
        g, v, w = cex["gap_m"], cex["v_host_mps"], cex["v_lead_mps"]
        ev = runtime.evaluate_exact(spec, g, v, w, 0)
        for c in ttc_cages:
            exact = Fraction(ev.cage_brakes[c.name])
            if exact > 0:
                why = _np_matches_state(spec, g, v, w)
                if why:
                    return why
                cex[f"brake:{c.name}"] = exact
                return None
        return "no TTC cage brakes at this state"

    return Query("semantics.ttc_opening_gap",
                 "with a positive gap that is constant or opening (v_host <= v_lead), no TTC cage brakes",
                 qb, [gap > 0, vh - vl <= 0], z3.And(*[b <= 0 for b in brakes.values()]),
                 {"gap_m": gap, "v_host_mps": vh, "v_lead_mps": vl}, replay)


def semantics_risk_monotone(spec: CageSpec) -> Query:
    qb = QueryBuilder()
    g1, vh1, vl = qb.real("gap_m@1"), qb.real("v_host_mps@1"), qb.real("v_lead_mps")
    g2, vh2 = qb.real("gap_m@2"), qb.real("v_host_mps@2")

    def demand(g: z3.ArithRef, vh: z3.ArithRef) -> z3.ArithRef:
        ms = rules.metrics(_Z3, g, vh, vl)
        bs = [rules.cage_brake(_Z3, c, ms[c.metric]) for c in spec.cages]
        out = bs[0]
        for b in bs[1:]:
            out = _z3_max(out, b)
        return out

    d1, d2 = demand(g1, vh1), demand(g2, vh2)

    def replay(cex: Counterexample) -> str | None:
        a, b, w, c, d = (cex[k] for k in ("gap_m@1", "v_host_mps@1", "v_lead_mps", "gap_m@2", "v_host_mps@2"))
        ev1, ev2 = runtime.evaluate_exact(spec, a, b, w, 0), runtime.evaluate_exact(spec, c, d, w, 0)
        e1, e2 = Fraction(ev1.arbitration.demand), Fraction(ev2.arbitration.demand)
        if e1 >= e2:
            return f"exact demands {e1} >= {e2}"
        # z3 likes states exactly on a breakpoint that no double holds (47/14, 0.1): the
        # float state may then round across it, so numpy is compared with the exact
        # evaluation of the same float state, not with the rational counterexample
        why = _np_matches_state(spec, a, b, w) or _np_matches_state(spec, c, d, w)
        if why:
            return why
        cex["demand@1"], cex["demand@2"] = e1, e2
        return None

    return Query("semantics.risk_monotone",
                 "over (gap, v_host, v_lead): less gap or more host speed never gives less braking",
                 qb, [g1 <= g2, vh1 >= vh2], d1 >= d2,
                 {"gap_m@1": g1, "v_host_mps@1": vh1, "v_lead_mps": vl, "gap_m@2": g2, "v_host_mps@2": vh2},
                 replay)


def catalogue(spec: CageSpec) -> list[Query]:
    """Every obligation of a spec, in report order."""
    out: list[Query] = []
    for cage in spec.cages:
        out += [cage_range(cage), cage_monotone(cage), cage_continuity(cage),
                cage_full_brake_at_contact(spec, cage)]
    out += [arbitration_dominance(spec), arbitration_minimality(spec),
            arbitration_transparency(spec), arbitration_exclusive_pedals(spec),
            arbitration_fail_safe(spec)]
    if spec.has_metric(Metric.TIME_TO_COLLISION):
        out.append(semantics_ttc_opening_gap(spec))
    out.append(semantics_risk_monotone(spec))
    return out
