"""Differential: numpy, torch, the compiled kernel, per-sample floats and exact
rationals on the same drawn states.

* numpy and torch (float64 and float32), the compiled float64 kernel and the
  per-sample Python-float baseline (``evaluate_scalar``) compute the same
  operations in the same order, so every output agrees **bit for bit**,
  including the sign of a zero pedal: IEEE leaves max(+0, -0) open (numpy
  returns +0, torch -0), and the rules normalise pedals to +0 (``+ 0``).
* float against exact: the statement and the tolerance are in
  :mod:`property_tests.tolerance` (claims 1-4); the tests here check every claim
  on every drawn sample, including that a float/exact disagreement only
  happens within the stated distance of a breakpoint and gives the adjacent
  segment's value.
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import example, given
from hypothesis import strategies as st

from cageverify import kernel, runtime
from cageverify.spec import Metric
from property_tests import oracle
from property_tests.budget import examples
from property_tests.harness import (
    columns,
    identical,
    outputs,
    row,
    run_numpy,
    run_torch,
)
from property_tests.strategies import (
    BUNDLED_TEXT,
    Sample,
    Scenario,
    State,
    Width,
    any_spec_texts,
    breakpoint_states,
    load,
    scenarios,
)
from property_tests.tolerance import (
    F32,
    F64,
    FloatFormat,
    check_cage,
    closing_representable,
    metric_error_bound,
    model_metrics,
    show,
)

# pinned: an action of +0 gave numpy brake +0 but torch brake -0 before pedals were normalised
PLUS_ZERO = Scenario.of(BUNDLED_TEXT, [Sample(State(100.0, 20.0, 20.0, 0.0), 0.0)])
# pinned: speeds of ~1e308 m/s overflow the closing speed: float TTC 0, exact TTC 1/2
CLOSING_OVERFLOW = Scenario.of(BUNDLED_TEXT, [Sample(State(1e308, 1e308, -1e308, 0.0), 0.3)])


def _agree(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    assert a.keys() == b.keys()
    for name in a:
        assert identical(a[name], b[name]), (name, a[name], b[name])


@given(text=any_spec_texts(), data=st.data())
@examples(0.5)
def test_cage_curve_within_stated_tolerance(text: str, data: st.DataObject) -> None:
    """Mirrors ``<cage>.range`` / ``.monotone``'s subject on the float side:
    runtime.cage_curve at float metrics on and beside breakpoints equals the
    exact cage within claims 2 and 3 (here the metric itself is exact)."""
    cages = load(text)
    states = data.draw(st.lists(breakpoint_states(cages), min_size=1, max_size=8))
    ms = [s.gap_m / s.v_host_mps if s.v_host_mps > 0 else 0.0 for s in states]
    ms = [m for m in ms if math.isfinite(m) and m >= 0] or [0.0]
    for cage in cages.cages:
        curve = runtime.cage_curve(cage, np.array(ms))
        for m_f, v in zip(ms, curve.tolist(), strict=True):
            chk = check_cage(F64, cage, Fraction(m_f), m_f, v)
            assert chk.ok, (cage.name, chk.why)


@given(sc=scenarios())
@example(sc=PLUS_ZERO)
@examples(0.5)
def test_numpy_and_torch_agree_float64(sc: Scenario) -> None:
    """The vehicle runs numpy, the trainer torch: the same bits."""
    _agree(outputs(run_numpy(sc.cages, sc.batch)), outputs(run_torch(sc.cages, sc.batch)))


@given(sc=scenarios(width=32))
@examples(0.5)
def test_numpy_and_torch_agree_float32(sc: Scenario) -> None:
    """Same in float32 (a float32 input stays float32 on both backends)."""
    n, t = run_numpy(sc.cages, sc.batch, 32), run_torch(sc.cages, sc.batch, 32)
    assert np.asarray(n.brake).dtype == np.float32
    _agree(outputs(n), outputs(t))


@pytest.mark.skipif(not kernel.available(), reason="numba is not installed: no compiled kernel")
@given(sc=scenarios(texts=st.just(BUNDLED_TEXT)))
@examples(0.5)
def test_compiled_kernel_agrees_with_numpy(sc: Scenario) -> None:
    """runtime.evaluate(backend="compiled") (the kernel traced from the rules)
    gives numpy's bits; bundled spec only, as each spec compiles its own kernel."""
    cols = columns(sc.batch)
    _agree(outputs(runtime.evaluate(sc.cages, *cols, backend="numpy")),
           outputs(runtime.evaluate(sc.cages, *cols, backend="compiled")))


@given(sc=scenarios())
@examples(0.5)
def test_scalar_baseline_agrees_with_numpy(sc: Scenario) -> None:
    """evaluate_scalar (plain Python floats, one sample) gives numpy float64's bits."""
    res = outputs(run_numpy(sc.cages, sc.batch))
    for i, s in enumerate(sc.batch):
        ev = runtime.evaluate_scalar(sc.cages, s.state.gap_m, s.state.v_host_mps,
                                     s.state.v_lead_mps, s.action)
        th, ttc = ev.metrics[Metric.TIME_HEADWAY], ev.metrics[Metric.TIME_TO_COLLISION]
        arb = ev.arbitration
        got = {
            "time_headway_s": math.inf if th.infinite else th.value,
            "time_to_collision_s": math.inf if ttc.infinite else ttc.value,
            "demand": arb.demand, "throttle": arb.throttle, "brake": arb.brake,
            "action": arb.action, "intervened": arb.intervened, "fault": ev.fault,
            **{f"cage:{k}": v for k, v in ev.cage_brakes.items()},
        }
        one = {k: np.array([v], dtype=bool if isinstance(v, bool | np.bool_) else np.float64)
               for k, v in got.items()}
        _agree(one, {k: v[i:i + 1] for k, v in res.items()})


def _check_float_against_exact(fmt: FloatFormat, sc: Scenario, width: Width) -> None:
    """Claims 1-4 of :mod:`property_tests.tolerance` for every non-fault sample."""
    res = run_numpy(sc.cages, sc.batch, width)
    for i, s in enumerate(sc.batch):
        r = row(res, i)
        g, vh, vl, a = s.state.gap_m, s.state.v_host_mps, s.state.v_lead_mps, s.action
        if r["fault"]:
            continue
        want = oracle.evaluate(sc.cages, g, vh, vl, a)
        # claim 1: metrics are correctly rounded, bit for bit
        model = model_metrics(fmt, g, vh, vl)
        reported = {Metric.TIME_HEADWAY: r["time_headway_s"],
                    Metric.TIME_TO_COLLISION: r["time_to_collision_s"]}
        representable = closing_representable(fmt, vh, vl)
        for metric in Metric:
            assert reported[metric] == model[metric], (i, metric, reported[metric], model[metric])
            m, m_f = want.metrics[metric], reported[metric]
            if m is not None and math.isfinite(m_f) and (representable or metric is Metric.TIME_HEADWAY):
                err = abs(Fraction(m_f) - m)
                assert err <= metric_error_bound(fmt, metric, m), (i, metric, show(err))
        if not representable:  # the stated deviation outside the envelope
            exact_ttc = want.metrics[Metric.TIME_TO_COLLISION]
            assert reported[Metric.TIME_TO_COLLISION] == 0.0 and exact_ttc is not None and exact_ttc < 1
        # claims 2 and 3: each cage's demand
        for cage in sc.cages.cages:
            if cage.metric is Metric.TIME_TO_COLLISION and not representable:
                continue
            chk = check_cage(fmt, cage, want.metrics[cage.metric], reported[cage.metric],
                             r[f"cage:{cage.name}"])
            assert chk.ok, (i, cage.name, chk.why)
        # claim 4: the arbitration of the float demands is exact
        demands = [Fraction(r[f"cage:{c.name}"]) for c in sc.cages.cages]
        arb = oracle.arbitrate(demands, Fraction(a), False)
        assert Fraction(r["demand"]) == arb.demand, (i, r)
        assert Fraction(r["brake"]) == arb.brake, (i, r)
        assert Fraction(r["throttle"]) == arb.throttle, (i, r)
        assert Fraction(r["action"]) == arb.action, (i, r)
        assert r["intervened"] is arb.intervened, (i, r)


@given(sc=scenarios())
@example(sc=CLOSING_OVERFLOW)
@examples(1.0)
def test_float64_within_stated_tolerance_of_exact(sc: Scenario) -> None:
    """Every obligation's implementation side, in float64, against the exact
    semantics: metrics, demands (breakpoint tolerance), arbitration."""
    _check_float_against_exact(F64, sc, 64)


@given(sc=scenarios(width=32))
@examples(0.5)
def test_float32_within_stated_tolerance_of_exact(sc: Scenario) -> None:
    """The same statement for float32 (the trainer's width), with u = 2^-24."""
    _check_float_against_exact(F32, sc, 32)
