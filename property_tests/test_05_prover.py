"""The prover against exact sampling and the suites' oracle: the test that would
catch an unsound encoding.

For random valid specs, every verdict of ``prover.prove`` is checked twice:

* against **sampling** of what runs (``runtime.evaluate_exact`` and
  ``runtime.cage_value_exact``, exact rationals) at dense points chosen from
  the spec (every breakpoint, its neighbours, midpoints, +inf, contact, an
  opening gap): a PROVED obligation shows no violation there; a REFUTED one's
  counterexample violates the statement when replayed here, independently of
  the prover's own replay;
* against the **oracle's exact decision** (:mod:`property_tests.oracle`) where
  one exists (the per-cage obligations, ``semantics.ttc_opening_gap``, the
  arbitration obligations and the vacuity of ``arbitration.transparency``).

An ERROR verdict (cageverify contradicting itself) always fails.
The most expensive tests of the folder, so they run last with fewer examples.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from fractions import Fraction
from itertools import pairwise

from hypothesis import example, given
from hypothesis import strategies as st

from cageverify import prover, runtime
from cageverify.prover import ProofVerdict
from cageverify.prover.engine import Counterexample
from cageverify.prover.obligations import semantics_risk_monotone
from cageverify.spec import Cage, CageSpec, Metric
from property_tests import oracle
from property_tests.budget import examples
from property_tests.strategies import (
    BUNDLED,
    BUNDLED_TEXT,
    ExactSample,
    exact_samples,
    load,
    spec_texts,
)
from property_tests.tolerance import F64, check_cage

F = Fraction
H = F(1, 10**12)  # the step beside a breakpoint at which a jump must show

# semantics.risk_monotone: prove() returned ERROR ("internal error: z3's counterexample does
# not replay (numpy demands 2.521818181818182, 3.0 differ from exact 1387/550, 299/110)") for a
# genuine counterexample: its second state has TTC = 1/10 exactly, on TTC0's breakpoint 0.1.
RISK_MONOTONE_ERROR_SPEC = """\
name = "random"
description = "drawn by hypothesis"

[[cage]]
name = "TTC0"
metric = "time_to_collision"
above = 2
segments = [
  { upto = 0.1, slope = "24/11", intercept = 2.5 },
  { upto = 1.5, slope = 0, intercept = 3 },
  { upto = 2, slope = 1.5, intercept = 1 },
  { upto = 4.1, slope = "4/3", intercept = "-4/3" },
]

[[cage]]
name = "TTC1"
metric = "time_to_collision"
above = 1
segments = [
  { upto = 2.05, slope = 0, intercept = 1 },
]
"""
RISK_MONOTONE_ERROR_CEX: Counterexample = {
    "gap_m@1": F(101, 100000), "v_host_mps@1": F(-899, 1000), "v_lead_mps": F(-1),
    "gap_m@2": F(1, 100), "v_host_mps@2": F(-9, 10),
}
# semantics.risk_monotone: ERROR again ("numpy demands -0.5, -0.4 differ from exact -1/2, 6/35"):
# the second state has TH = 47/14 exactly, on the (rising) cage's only breakpoint
RISK_MONOTONE_ERROR_SPEC_2 = """\
name = "random"
description = "drawn by hypothesis"

[[cage]]
name = "TH0"
metric = "time_headway"
above = -0.4
segments = [
  { upto = "47/14", slope = 0.2, intercept = -0.5 },
]

[[cage]]
name = "TH1"
metric = "time_headway"
above = -0.4
segments = [
  { upto = "47/14", slope = 0.2, intercept = -0.5 },
]
"""
RISK_MONOTONE_ERROR_CEX_2: Counterexample = {
    "gap_m@1": F(0), "v_host_mps@1": F(13, 16), "v_lead_mps": F(0),
    "gap_m@2": F(2209, 980), "v_host_mps@2": F(47, 70),
}


# ------------------------------------------------------------- sampling what runs


def _values(cage: Cage, ms: list[oracle.ExactMetric]) -> list[Fraction]:
    return [runtime.cage_value_exact(cage, m) for m in ms]


def _range_sampled_ok(cage: Cage) -> bool:
    return all(0 <= v <= 1 for v in _values(cage, oracle.sample_metrics(cage)))


def _monotone_sampled_ok(cage: Cage) -> bool:
    vs = _values(cage, oracle.sample_metrics(cage))  # ascending metric, +inf last
    return all(a >= b for a, b in pairwise(vs))


def _jump_seen(cage: Cage, p: Fraction) -> bool:
    """A jump at ``p`` is visible: the value moves more over H than any slope allows."""
    return abs(runtime.cage_value_exact(cage, p + H) - runtime.cage_value_exact(cage, p)) > oracle.lipschitz(cage) * H


def _continuity_sampled_ok(cage: Cage) -> bool:
    return not any(_jump_seen(cage, b) for b in cage.bounds if b >= 0)


_CONTACT_STATES = [(g, v, w) for g in (F(0), F(-1), F(-1, 10**9)) for v in (F(-1), F(0), F(1), F(30))
                   for w in (F(-1), F(0), F(30))]


def _contact_sampled_ok(cages: CageSpec, cage: Cage) -> bool:
    return all(F(runtime.evaluate_exact(cages, g, v, w, 0).cage_brakes[cage.name]) == 1
               for g, v, w in _CONTACT_STATES)


def _targets(cages: CageSpec, metric: Metric) -> list[oracle.ExactMetric]:
    bounds = {b for c in cages.cages if c.metric is metric for b in c.bounds if b > 0}
    pts = {F(1, 10), F(1), F(100)} | bounds | {b + F(1, 1000) for b in bounds} | {b - F(1, 1000) for b in bounds}
    return [*sorted(p for p in pts if p > 0), None]


def state_grid(cages: CageSpec) -> list[tuple[Fraction, Fraction, Fraction]]:
    """Finite states putting TH and TTC on (and beside) every breakpoint, at +inf, and at contact."""
    g = F(1)
    out = [(F(0), F(0), F(0)), (F(-1), F(5), F(3)), (F(0), F(20), F(10))]
    for m in _targets(cages, Metric.TIME_HEADWAY):
        vh = g / m if m is not None else F(0)
        for n in _targets(cages, Metric.TIME_TO_COLLISION):
            vl = vh - g / n if n is not None else vh  # None: closing speed exactly 0
            out.append((g, vh, vl))
    return out


_ACTIONS = [F(-3, 2), F(-1), F(-1, 2), F(0), F(3, 10), F(1), F(2)]


def _arbitration_sampled_ok(cages: CageSpec, oid: str) -> bool:
    """The arbitration statements on the exact runtime over the grid (fail-safe: NaN inputs)."""
    if oid == "arbitration.fail_safe":
        for g, v, w in state_grid(cages)[:20]:
            for bad in ((math.nan, v, w, F(0)), (g, math.inf, w, F(0)), (g, v, w, math.nan)):
                arb = runtime.evaluate_exact(cages, *bad).arbitration
                if not (F(arb.brake) == 1 and F(arb.throttle) == 0):
                    return False
        return True
    for g, v, w in state_grid(cages):
        for a in _ACTIONS:
            ev = runtime.evaluate_exact(cages, g, v, w, a)
            arb, brakes = ev.arbitration, [F(b) for b in ev.cage_brakes.values()]
            b_pi = oracle.policy_brake(a)
            sat = oracle.saturate(a)
            ok = {
                "arbitration.dominance": arb.brake >= b_pi and all(arb.brake >= b for b in brakes),
                "arbitration.minimality": arb.brake == max([b_pi, *brakes]),
                "arbitration.transparency": not all(b <= b_pi for b in brakes) or (
                    arb.action == sat and arb.throttle == max(sat, 0) and arb.brake == b_pi
                    and not arb.intervened),
                "arbitration.exclusive_pedals": not (arb.throttle > 0 and arb.brake > 0),
            }[oid]
            if not ok:
                return False
    return True


def _opening_sampled_ok(cages: CageSpec) -> bool:
    ttc = [c for c in cages.cages if c.metric is Metric.TIME_TO_COLLISION]
    for g in (F(1, 10**6), F(1), F(100)):
        for v, w in ((F(0), F(0)), (F(10), F(10)), (F(10), F(20)), (F(-1), F(0))):
            ev = runtime.evaluate_exact(cages, g, v, w, 0)
            if any(F(ev.cage_brakes[c.name]) > 0 for c in ttc):
                return False
    return True


def _demand(cages: CageSpec, g: Fraction, v: Fraction, w: Fraction) -> Fraction:
    return F(runtime.evaluate_exact(cages, g, v, w, 0).arbitration.demand)


def _risk_monotone_sampled_ok(cages: CageSpec) -> bool:
    """Along each axis of a product grid (enough: a joint violation implies an
    axis-wise one at a grid point): demand non-increasing in gap, non-decreasing in v_host."""
    bounds = sorted({b for c in cages.cages for b in c.bounds if b > 0})
    gaps = sorted({F(-1), F(0), F(1), F(5), F(20), F(100), *(b * 10 for b in bounds)})
    speeds = [F(-1), F(0), F(1, 2), F(5), F(10), F(20)]
    for w in (F(-1), F(0), F(5)):
        d = {(g, v): _demand(cages, g, v, w) for g in gaps for v in speeds}
        for v in speeds:
            if any(d[(a, v)] < d[(b, v)] for a, b in pairwise(gaps)):
                return False
        for g in gaps:
            if any(d[(g, a)] > d[(g, b)] for a, b in pairwise(speeds)):
                return False
    return True


# ------------------------------------------------------------- replaying counterexamples here


def _metric(cex: Counterexample, key: str) -> oracle.ExactMetric:
    v = cex[key]
    assert v is None or isinstance(v, Fraction), (key, v)
    return v


def _cage_cex_violates(cages: CageSpec, cage: Cage, kind: str, cex: Counterexample) -> bool:
    n = cage.name
    if kind == "range":
        m = _metric(cex, f"{n}.metric")
        value = runtime.cage_value_exact(cage, m)
        return not 0 <= value <= 1 and oracle.cage_value(cage, m) == value
    if kind == "monotone":
        lo, hi = _metric(cex, f"{n}.metric@lo"), _metric(cex, f"{n}.metric@hi")
        ordered = hi is None or (lo is not None and lo <= hi)
        return ordered and runtime.cage_value_exact(cage, lo) < runtime.cage_value_exact(cage, hi) \
            and oracle.cage_value(cage, lo) < oracle.cage_value(cage, hi)
    if kind == "continuity":
        at = _metric(cex, f"{n}.metric")
        assert at is not None
        return (runtime.cage_value_exact(cage, at) != runtime.cage_value_exact(cage, at, closed_right=False)
                and at in oracle.jump_points(cage) and _jump_seen(cage, at))
    if kind == "full_brake_at_contact":
        g, v, w = (_metric(cex, k) for k in ("gap_m", "v_host_mps", "v_lead_mps"))
        assert g is not None and v is not None and w is not None
        return g <= 0 and F(runtime.evaluate_exact(cages, g, v, w, 0).cage_brakes[n]) != 1
    raise AssertionError(kind)


def _risk_cex_violates(cages: CageSpec, cex: Counterexample) -> bool:
    g1, v1, w, g2, v2 = (_metric(cex, k) for k in ("gap_m@1", "v_host_mps@1", "v_lead_mps",
                                                   "gap_m@2", "v_host_mps@2"))
    assert None not in (g1, v1, w, g2, v2)
    ordered = g1 <= g2 and v1 >= v2  # type: ignore[operator]
    exact_1, exact_2 = _demand(cages, g1, v1, w), _demand(cages, g2, v2, w)  # type: ignore[arg-type]
    o1 = oracle.evaluate(cages, g1, v1, w, F(0)).arbitration.demand  # type: ignore[arg-type]
    o2 = oracle.evaluate(cages, g2, v2, w, F(0)).arbitration.demand  # type: ignore[arg-type]
    return ordered and exact_1 < exact_2 and o1 < o2


def _opening_cex_violates(cages: CageSpec, cex: Counterexample) -> bool:
    g, v, w = (_metric(cex, k) for k in ("gap_m", "v_host_mps", "v_lead_mps"))
    assert g is not None and v is not None and w is not None
    ev = runtime.evaluate_exact(cages, g, v, w, 0)
    return g > 0 and v <= w and any(F(ev.cage_brakes[c.name]) > 0 for c in cages.cages
                                    if c.metric is Metric.TIME_TO_COLLISION)


# ------------------------------------------------------------- the checks


_PER_CAGE: dict[str, tuple[Callable[[Cage], bool], Callable[[CageSpec, Cage], bool]]] = {
    "range": (oracle.range_holds, lambda s, c: _range_sampled_ok(c)),
    "monotone": (oracle.monotone_holds, lambda s, c: _monotone_sampled_ok(c)),
    "continuity": (oracle.continuity_holds, lambda s, c: _continuity_sampled_ok(c)),
    "full_brake_at_contact": (oracle.full_brake_at_contact_holds, _contact_sampled_ok),
}


def _cex_violates(cages: CageSpec, r: prover.ObligationResult) -> bool:
    """Replayed here, exactly: does the counterexample violate the obligation's statement?"""
    cex = r.counterexample
    if cex is None:
        return False
    head, _, kind = r.id.partition(".")
    if kind in _PER_CAGE:
        return _cage_cex_violates(cages, cages.cage(head), kind, cex)
    if r.id == "semantics.ttc_opening_gap":
        return _opening_cex_violates(cages, cex)
    if r.id == "semantics.risk_monotone":
        return _risk_cex_violates(cages, cex)
    return False  # the arbitration holds for every spec: no counterexample is genuine


def check_result(cages: CageSpec, r: prover.ObligationResult) -> None:
    """One verdict against the oracle's decision, sampling and an independent replay.

    An ERROR verdict is checked for soundness too (its counterexample must be
    genuine: the error is then in the replay, not in the encoding); that no
    verdict is an ERROR at all is :func:`test_prover_never_reports_an_internal_error`.
    """
    what = f"{r.id}: {r.verdict.value} ({r.reason}); counterexample {r.counterexample}"
    head, _, kind = r.id.partition(".")
    refuted = r.verdict in (ProofVerdict.REFUTED, ProofVerdict.ERROR)
    if refuted:
        assert _cex_violates(cages, r), what
    if kind in _PER_CAGE:
        cage = cages.cage(head)
        decide, sampled_ok = _PER_CAGE[kind]
        holds = decide(cage)
        assert (r.verdict is ProofVerdict.PROVED) if holds else refuted, what
        if holds:
            assert sampled_ok(cages, cage), what
    elif head == "arbitration":
        # the arbitration holds for every spec; transparency is vacuous (UNKNOWN) iff no
        # finite state has every demand <= 1, since b_pi <= 1
        if r.id == "arbitration.transparency" and not oracle.quiet_state_exists(cages):
            assert r.verdict is ProofVerdict.UNKNOWN and (r.reason or "").startswith("vacuous"), what
        else:
            assert r.verdict is ProofVerdict.PROVED, what
            assert _arbitration_sampled_ok(cages, r.id), what
    elif r.id == "semantics.ttc_opening_gap":
        holds = oracle.ttc_opening_gap_holds(cages)
        assert (r.verdict is ProofVerdict.PROVED) if holds else refuted, what
        if holds:
            assert _opening_sampled_ok(cages), what
    elif r.id == "semantics.risk_monotone":
        # nonlinear (gap / v): z3 may answer unknown; a proof must hold up under sampling
        if r.verdict is ProofVerdict.PROVED:
            assert _risk_monotone_sampled_ok(cages), what
    else:
        raise AssertionError(f"obligation {r.id} has no check here: add one")


@st.composite
def _risk_pairs(draw: st.DrawFn) -> tuple[str, Counterexample]:
    """A spec and two exact states ordered as in semantics.risk_monotone (less
    gap, more host speed, same lead), the second one placed on a breakpoint."""
    text = draw(spec_texts(max_cages=2))
    s2: ExactSample = draw(exact_samples(load(text)))
    vals = [s2.gap_m, s2.v_host_mps, s2.v_lead_mps]
    if not all(isinstance(x, Fraction) or math.isfinite(x) for x in vals):
        vals = [F(1), F(10), F(0)]
    g2, v2, w = (F(x) for x in vals)
    dg = draw(st.sampled_from([F(0), F(1, 100), F(1), F(10)]))
    dv = draw(st.sampled_from([F(0), F(1, 100), F(1), F(10)]))
    return text, {"gap_m@1": g2 - dg, "v_host_mps@1": v2 + dv, "v_lead_mps": w,
                  "gap_m@2": g2, "v_host_mps@2": v2}


def _numpy_within_tolerance(cages: CageSpec, g: Fraction, v: Fraction, w: Fraction) -> bool:
    """The numpy runtime at the state rounded to float64 (as the replay runs it)
    keeps the tolerance claims of :mod:`property_tests.tolerance`."""
    gf, vf, wf = float(g), float(v), float(w)
    res = runtime.evaluate(cages, [gf], [vf], [wf], [0.0])
    want = oracle.evaluate(cages, gf, vf, wf, 0.0)
    reported = {Metric.TIME_HEADWAY: float(res.time_headway_s[0]),
                Metric.TIME_TO_COLLISION: float(res.time_to_collision_s[0])}
    return all(check_cage(F64, c, want.metrics[c.metric], reported[c.metric],
                          float(res.cage_brake[c.name][0])).ok for c in cages.cages)


@given(pair=_risk_pairs())
# semantics.risk_monotone: genuine counterexample (exact demands 1387/550 < 299/110) that the
# obligation's replay rejects because numpy's TTC at the rounded state falls past breakpoint 0.1
@example(pair=(RISK_MONOTONE_ERROR_SPEC, RISK_MONOTONE_ERROR_CEX))
# semantics.risk_monotone: the same, on TH = 47/14 (exact demands -1/2 < 6/35; numpy -0.5 < -0.4)
@example(pair=(RISK_MONOTONE_ERROR_SPEC_2, RISK_MONOTONE_ERROR_CEX_2))
@examples(0.5)
def test_risk_monotone_replay_accepts_genuine_counterexamples(pair: tuple[str, Counterexample]) -> None:
    """semantics.risk_monotone's replay: a counterexample the exact semantics
    confirms must replay (REFUTED), not be called an internal error, whenever
    the numpy runtime at the rounded states is within the stated float
    tolerance -- rounding across a breakpoint is not cageverify contradicting itself."""
    text, cex = pair
    cages = load(text)
    if not _risk_cex_violates(cages, cex):
        return  # not a counterexample: nothing to replay
    states = [(cex["gap_m@1"], cex["v_host_mps@1"]), (cex["gap_m@2"], cex["v_host_mps@2"])]
    w = cex["v_lead_mps"]
    assert all(_numpy_within_tolerance(cages, g, v, w) for g, v in states)  # type: ignore[arg-type]
    problem = semantics_risk_monotone(cages).replay(dict(cex))
    assert problem is None, problem


def test_bundled_verdicts() -> None:
    """The paper's cages: everything holds but TH.continuity, refuted at TH = 8/5
    (brake 1/5 on the bound, 0 just past it): a finding about eq. (11)."""
    report = prover.prove(BUNDLED)
    verdicts = {r.id: r.verdict for r in report.results}
    assert verdicts.pop("TH.continuity") is ProofVerdict.REFUTED
    assert set(verdicts.values()) == {ProofVerdict.PROVED}, verdicts
    cex = report.result("TH.continuity").counterexample
    assert cex is not None and cex["TH.metric"] == F(8, 5)
    assert (cex["left"], cex["right"]) == (F(1, 5), F(0))
    for r in report.results:
        check_result(BUNDLED, r)


@given(text=spec_texts(max_cages=2))
# TH.continuity (bundled kuutti2021): refuted at TH = 8/5, left 1/5, right 0
@example(text=BUNDLED_TEXT)
@examples(0.2, minimum=10)
def test_prover_agrees_with_oracle_and_sampling(text: str) -> None:
    """Soundness of every obligation of a random spec: PROVED holds under
    sampling and the oracle; a counterexample (REFUTED, or ERROR) replays here."""
    cages = load(text)
    for r in prover.prove(cages).results:
        check_result(cages, r)


@given(text=spec_texts(max_cages=2))
# semantics.risk_monotone: prove() gave ERROR for a genuine counterexample on a breakpoint
@example(text=RISK_MONOTONE_ERROR_SPEC)
# semantics.risk_monotone: the same, on TH = 47/14
@example(text=RISK_MONOTONE_ERROR_SPEC_2)
@examples(0.2, minimum=10)
def test_prover_never_reports_an_internal_error(text: str) -> None:
    """The engine's contract: ERROR means cageverify contradicted itself, so a
    valid spec never gets one. (Each obligation is decided in its own z3 context
    with fixed seeds, so the model z3 returns no longer depends on what ran before
    in the process; the replay test below pins the underlying defect anyway.)"""
    for r in prover.prove(load(text)).results:
        assert r.verdict is not ProofVerdict.ERROR, f"{r.id}: {r.reason}; counterexample {r.counterexample}"
