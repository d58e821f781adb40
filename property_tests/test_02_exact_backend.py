"""The exact-rational backend against the suites' independent oracle.

No floats are compared here, so the agreement is exact: the executable twin,
evaluated in rationals, computes the semantics of :mod:`cageverify.rules`'
docstring to the last digit, on states placed exactly on breakpoints, at
contact, at rest, with an opening gap, and with non-finite inputs.
This is what catches a wrong rule that every backend would share (a slope, a
segment boundary, a metric corner): the float suites only compare backends.
"""

from __future__ import annotations

from fractions import Fraction

from hypothesis import example, given
from hypothesis import strategies as st

from cageverify import runtime
from cageverify.spec import Metric
from property_tests import oracle
from property_tests.budget import examples
from property_tests.strategies import (
    BUNDLED_TEXT,
    ExactSample,
    ExactScenario,
    any_spec_texts,
    exact_scenarios,
    load,
)


def _exact_metric(mv: object) -> oracle.ExactMetric:
    if bool(mv.infinite):  # type: ignore[attr-defined]
        return None
    return Fraction(mv.value)  # type: ignore[attr-defined]


@given(text=any_spec_texts(), data=st.data())
@examples(1.0)
def test_cage_value_exact_matches_oracle(text: str, data: st.DataObject) -> None:
    """Mirrors the per-cage obligations' subject: runtime.cage_value_exact is the
    cage's piecewise-linear map, closed on the right (and, with
    ``closed_right=False``, the right-hand limit the continuity obligation uses)."""
    cages = load(text)
    cage = data.draw(st.sampled_from(cages.cages))
    for m in oracle.sample_metrics(cage):
        assert runtime.cage_value_exact(cage, m) == oracle.cage_value(cage, m), m
        assert (runtime.cage_value_exact(cage, m, closed_right=False)
                == oracle.cage_value(cage, m, closed_right=False)), m


@given(sc=exact_scenarios())
@example(sc=ExactScenario.of(BUNDLED_TEXT, ExactSample(Fraction(0), Fraction(0), Fraction(0), Fraction(1))))
@example(sc=ExactScenario.of(BUNDLED_TEXT, ExactSample(Fraction(8), Fraction(5), Fraction(1), Fraction(0))))
@example(sc=ExactScenario.of(BUNDLED_TEXT, ExactSample(Fraction(5), Fraction(1), Fraction(2), Fraction(1))))
@examples(2.0)
def test_evaluate_exact_matches_oracle(sc: ExactScenario) -> None:
    """Mirrors every obligation's implementation side: metrics (TH, TTC and their
    corners), each cage's demand, the fault mask and the arbitration, exactly."""
    s = sc.sample
    ev = runtime.evaluate_exact(sc.cages, s.gap_m, s.v_host_mps, s.v_lead_mps, s.action)
    want = oracle.evaluate(sc.cages, s.gap_m, s.v_host_mps, s.v_lead_mps, s.action)
    assert bool(ev.fault) is want.fault
    if not want.fault:
        for metric in Metric:
            assert _exact_metric(ev.metrics[metric]) == want.metrics[metric], metric
    assert {k: Fraction(v) for k, v in ev.cage_brakes.items()} == want.cage_brake
    arb, w = ev.arbitration, want.arbitration
    assert Fraction(arb.demand) == w.demand
    assert Fraction(arb.brake) == w.brake
    assert Fraction(arb.throttle) == w.throttle
    assert Fraction(arb.action) == w.action
    assert bool(arb.intervened) is w.intervened
