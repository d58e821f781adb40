"""Arbitration properties of the float runtime (numpy), for the bundled spec and random specs.

Each test mirrors one ``arbitration.*`` obligation of
:mod:`cageverify.prover.obligations`, but on what runs in the vehicle: float64
arrays with zeros of both signs, subnormals, huge values, NaN and inf. The
statements are written from the runtime's outputs alone (``b_pi`` is computed
here from the action), never from :mod:`cageverify.rules`.

What *bounded output* guarantees, and what not: throttle is always in [0, 1]
and brake >= 0 (b_pi is in [0, 1], and a cage only overrides with a demand
above b_pi). The brake's upper end is max(1, the largest cage value): a valid
spec may demand more than 1, which the prover's ``<cage>.range`` reports. For
a spec whose range obligations hold, the brake is in [0, 1] up to the float
rounding of the cage values (tolerance claim 3); for the bundled spec exactly.
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
from hypothesis import example, given
from hypothesis import strategies as st

from cageverify import runtime
from property_tests import oracle
from property_tests.budget import examples
from property_tests.harness import (
    columns,
    identical,
    outputs,
    policy_brake,
    row,
    run_numpy,
    same_bits,
    saturate,
)
from property_tests.strategies import (
    BUNDLED_TEXT,
    Sample,
    Scenario,
    State,
    any_spec_texts,
    fault_samples,
    scenarios,
)
from property_tests.tolerance import F64

# pinned: a host at rest at contact with gas requested -- contact wins (TH = TTC = 0)
AT_REST_CONTACT = Scenario.of(BUNDLED_TEXT, [Sample(State(0.0, 0.0, 0.0, 0.0), 1.0)])
# pinned: the policy's -0.0 must come back as -0.0 (bit-exact pass-through)
NEGATIVE_ZERO = Scenario.of(BUNDLED_TEXT, [Sample(State(100.0, 20.0, 20.0, 0.0), -0.0)])


def _cage_values(r: dict[str, float], sc: Scenario) -> list[float]:
    return [r[f"cage:{c.name}"] for c in sc.cages.cages]


@given(sc=scenarios())
@example(sc=AT_REST_CONTACT)
@examples(1.0)
def test_dominance(sc: Scenario) -> None:
    """arbitration.dominance: applied brake >= every cage's demand and >= b_pi."""
    res = run_numpy(sc.cages, sc.batch)
    for i, s in enumerate(sc.batch):
        r = row(res, i)
        if r["fault"]:
            continue  # fail-safe has its own test
        assert r["brake"] >= policy_brake(s.action), (i, r)
        for v in _cage_values(r, sc):
            assert r["brake"] >= v, (i, r)


@given(sc=scenarios())
@examples(1.0)
def test_minimality(sc: Scenario) -> None:
    """arbitration.minimality: applied brake == max(b_pi, every demand), and the
    reported demand is the largest cage demand (no cage dropped)."""
    res = run_numpy(sc.cages, sc.batch)
    for i, s in enumerate(sc.batch):
        r = row(res, i)
        if r["fault"]:
            continue
        vals = _cage_values(r, sc)
        assert r["demand"] == max(vals), (i, r)
        assert r["brake"] == max([policy_brake(s.action), *vals]), (i, r)


@given(sc=scenarios())
@example(sc=NEGATIVE_ZERO)
@examples(1.0)
def test_transparency(sc: Scenario) -> None:
    """arbitration.transparency: with no fault and no demand above b_pi, the
    policy's (saturated) command passes *bit for bit* and nothing is flagged;
    and conversely the cage intervenes exactly on a fault or a demand above b_pi."""
    res = run_numpy(sc.cages, sc.batch)
    action_out = np.asarray(res.action)
    for i, s in enumerate(sc.batch):
        r = row(res, i)
        b_pi = policy_brake(s.action) if math.isfinite(s.action) else math.nan
        quiet = not r["fault"] and all(v <= b_pi for v in _cage_values(r, sc))
        assert r["intervened"] is (not quiet), (i, r)
        if quiet:
            a = saturate(s.action)
            assert same_bits(action_out[i:i + 1], np.array([a])), (i, r, a)
            if -1.0 <= s.action <= 1.0:
                assert same_bits(action_out[i:i + 1], np.array([s.action])), (i, r)
            assert r["throttle"] == max(a, 0.0), (i, r)
            assert r["brake"] == b_pi, (i, r)


@given(sc=scenarios())
@examples(1.0)
def test_exclusive_pedals(sc: Scenario) -> None:
    """arbitration.exclusive_pedals: never throttle > 0 and brake > 0 together;
    and the applied command is throttle - brake (the CageResult's convention)."""
    res = run_numpy(sc.cages, sc.batch)
    for i in range(len(sc.batch)):
        r = row(res, i)
        assert not (r["throttle"] > 0 and r["brake"] > 0), (i, r)
        assert r["action"] == r["throttle"] - r["brake"], (i, r)


@given(sc=scenarios())
@examples(1.0)
def test_bounded_output(sc: Scenario) -> None:
    """Bounded output (see the module docstring for what is guaranteed):
    throttle in [0, 1], brake in [0, max(1, sup cage)], action in [-that, 1],
    zero pedals +0;
    brake <= 1 (+ rounding) when every ``<cage>.range`` holds; exactly for the bundled spec."""
    res = run_numpy(sc.cages, sc.batch)
    sups = [oracle.value_bounds(c)[1] for c in sc.cages.cages]
    slack = max(F64.unit_roundoff * 8 * (abs(s.slope) * abs(s.upto) + abs(s.intercept)) + 4 * F64.tiny
                for c in sc.cages.cages for s in c.segments)
    top = max(Fraction(1), *sups) + slack
    in_range = all(oracle.range_holds(c) for c in sc.cages.cages)
    for i in range(len(sc.batch)):
        r = row(res, i)
        assert 0.0 <= r["throttle"] <= 1.0, (i, r)
        assert r["brake"] >= 0.0, (i, r)
        # a zero pedal is +0, never -0 (the rules normalise it: backends differ on max(-0, +0))
        assert math.copysign(1.0, r["throttle"]) > 0 and math.copysign(1.0, r["brake"]) > 0, (i, r)
        assert Fraction(r["brake"]) <= top, (i, r)
        assert -Fraction(r["action"]) <= top and r["action"] <= 1.0, (i, r)
        if in_range:
            assert Fraction(r["brake"]) <= 1 + slack, (i, r)
        if sc.bundled:
            assert 0.0 <= r["brake"] <= 1.0 and -1.0 <= r["action"] <= 1.0, (i, r)


@given(sc=st.builds(Scenario.of, any_spec_texts(), st.lists(fault_samples(), min_size=1, max_size=8)))
@example(sc=Scenario.of(BUNDLED_TEXT, [Sample(State(math.nan, 20.0, 20.0, 0.0), -1.0)]))
@example(sc=Scenario.of(BUNDLED_TEXT, [Sample(State(100.0, 20.0, 20.0, 0.0), math.nan)]))
@example(sc=Scenario.of(BUNDLED_TEXT, [Sample(State(math.inf, 20.0, 20.0, 0.0), 0.5)]))
@example(sc=Scenario.of(BUNDLED_TEXT, [Sample(State(100.0, 20.0, 20.0, 0.0), -math.inf)]))
@examples(1.0)
def test_fail_safe(sc: Scenario) -> None:
    """arbitration.fail_safe: any NaN or inf in gap, speeds or action is a fault:
    every cage demands 1, brake 1, throttle 0, action -1, flagged as an intervention."""
    res = run_numpy(sc.cages, sc.batch)
    for i in range(len(sc.batch)):
        r = row(res, i)
        assert r["fault"] and r["intervened"], (i, r)
        assert (r["brake"], r["throttle"], r["action"], r["demand"]) == (1.0, 0.0, -1.0, 1.0), (i, r)
        assert all(v == 1.0 for v in _cage_values(r, sc)), (i, r)


@given(sc=scenarios(max_size=8))
@examples(0.5)
def test_determinism_and_batch_invariance(sc: Scenario) -> None:
    """Determinism: the same inputs give the same bits, called twice, one sample
    at a time, inside a batch straddling the runtime's chunk boundary, and as
    lists instead of arrays."""
    cols = columns(sc.batch)
    first = runtime.evaluate(sc.cages, *cols)
    again = runtime.evaluate(sc.cages, *cols)
    as_lists = runtime.evaluate(sc.cages, *(c.tolist() for c in cols))
    pad = runtime.CHUNK - len(sc.batch) // 2  # the batch sits across two chunks
    big = [np.concatenate([np.full(pad, c[0]), c, np.full(3, c[-1])]) for c in cols]
    straddle = runtime.evaluate(sc.cages, *big)
    n = len(sc.batch)
    for name, ref in outputs(first).items():
        assert identical(ref, outputs(again)[name]), name
        assert identical(ref, outputs(as_lists)[name]), name
        assert identical(ref, outputs(straddle)[name][pad:pad + n]), name
    for i in range(n):
        one = outputs(runtime.evaluate(sc.cages, *(c[i:i + 1] for c in cols)))
        for name, ref in outputs(first).items():
            assert identical(one[name], ref[i:i + 1]), (i, name)
