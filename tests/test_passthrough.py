"""Transparency at run time (eq. (13)): when no cage demands more than the policy's
own brake and the inputs are finite, the policy's command passes through unchanged,
bit for bit; actions outside [-1, 1] saturate."""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest
import torch

from cageverify import runtime
from cageverify.spec import CageSpec

#: actions in [-1, 1] whose bits are easy to get wrong: signed zeros, subnormals,
#: the ends of the range and their neighbours
TRICKY_ACTIONS = np.array([
    0.0, -0.0, 5e-324, -5e-324, 2.2250738585072014e-308, -1e-300, 1e-17, 0.1, -0.1, 0.3,
    1.0, -1.0, np.nextafter(1.0, 0.0), np.nextafter(-1.0, 0.0), 0.7, -0.7, 1 / 3, -2 / 3,
])


def idle_states(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """States where no cage brakes: TH = 100 / 20 = 5 s, constant gap (TTC = inf)."""
    return np.full(n, 100.0), np.full(n, 20.0), np.full(n, 20.0)


def same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    return a.dtype == b.dtype and np.array_equal(a.view(np.uint64), b.view(np.uint64))


def test_idle_action_passes_bit_for_bit(bundled: CageSpec) -> None:
    """With no demand every action in [-1, 1] comes back with the same bits."""
    a = TRICKY_ACTIONS.copy()
    r = runtime.evaluate(bundled, *idle_states(a.size), a)
    assert not r.intervened.any() and not r.fault.any()
    assert same_bits(r.action, a)
    assert np.array_equal(r.throttle, np.maximum(a, 0.0))
    assert np.array_equal(r.brake, np.maximum(-a, 0.0))
    assert (r.throttle >= 0).all() and (r.brake >= 0).all()
    assert np.all((r.throttle == 0) | (r.brake == 0))  # never both pedals


def test_idle_action_passes_bit_for_bit_torch(bundled: CageSpec) -> None:
    """The same on the torch backend."""
    a = torch.from_numpy(TRICKY_ACTIONS.copy())
    gap, vh, vl = (torch.from_numpy(x) for x in idle_states(a.numel()))
    r = runtime.evaluate(bundled, gap, vh, vl, a)
    assert not bool(r.intervened.any())
    assert same_bits(r.action.numpy(), a.numpy())
    assert torch.equal(r.throttle, torch.clamp(a, min=0.0))
    assert torch.equal(r.brake, torch.clamp(-a, min=0.0))


def test_policy_braking_at_least_the_demand_passes(bundled: CageSpec) -> None:
    """TH 0.8 demands 0.7: a policy braking 0.7 (the same double) or more keeps
    control, and its action comes back with the same bits."""
    a = np.array([-0.7, -0.75, -0.9, -1.0, np.nextafter(-0.7, -1.0)])
    n = a.size
    r = runtime.evaluate(bundled, np.full(n, 20.0), np.full(n, 25.0), np.full(n, 25.0), a)
    assert np.all(r.demand == 1.5 - 0.8)
    assert not r.intervened.any()
    assert same_bits(r.action, a)
    assert np.array_equal(r.brake, -a) and np.all(r.throttle == 0)


def test_policy_braking_less_than_the_demand_is_overridden(bundled: CageSpec) -> None:
    """One float less braking than the demand is an intervention: brake = demand."""
    demand = 1.5 - 0.8
    a = np.array([np.nextafter(-demand, 0.0), 0.0, 0.5])
    r = runtime.evaluate(bundled, np.full(3, 20.0), np.full(3, 25.0), np.full(3, 25.0), a)
    assert r.intervened.all()
    assert np.all(r.brake == demand) and np.all(r.throttle == 0) and np.all(r.action == -demand)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_pass_through(bundled: CageSpec, seed: int) -> None:
    """On random finite states, wherever the arbiter did not intervene the applied
    command is the (saturated) policy command, bit for bit; wherever it did, the
    brake is the demand and the throttle 0."""
    rng = np.random.default_rng(seed)
    n = 20_000
    gap = rng.uniform(-2.0, 150.0, n)
    vh = rng.uniform(0.0, 40.0, n)
    vl = rng.uniform(10.0, 40.0, n)
    a = rng.uniform(-1.0, 1.0, n)
    a[rng.choice(n, 50, replace=False)] = -0.0
    r = runtime.evaluate(bundled, gap, vh, vl, a)
    quiet = ~r.intervened
    assert 1000 < quiet.sum() < n - 1000  # both branches well populated
    assert not r.fault.any()
    assert same_bits(r.action[quiet], a[quiet])
    assert np.array_equal(r.throttle[quiet], np.maximum(a[quiet], 0.0))
    assert np.array_equal(r.brake[quiet], np.maximum(-a[quiet], 0.0))
    # quiet means no demand above b_pi, and the converse
    b_pi = np.maximum(-a, 0.0)
    assert np.array_equal(quiet, ~(r.demand > b_pi))
    loud = r.intervened
    assert np.array_equal(r.brake[loud], r.demand[loud])
    assert np.all(r.throttle[loud] == 0)
    assert np.array_equal(r.action[loud], -r.demand[loud])


@pytest.mark.parametrize(("action", "applied", "throttle", "brake"), [
    (1.5, 1.0, 1.0, 0.0),
    (1e300, 1.0, 1.0, 0.0),
    (np.nextafter(1.0, 2.0), 1.0, 1.0, 0.0),
    (-3.0, -1.0, 0.0, 1.0),
    (-1e300, -1.0, 0.0, 1.0),
])
def test_actions_outside_the_range_saturate(bundled: CageSpec, action: float, applied: float,
                                            throttle: float, brake: float) -> None:
    """An action outside [-1, 1] is saturated to it (no demand, no fault)."""
    r = runtime.evaluate(bundled, *idle_states(1), np.array([action]))
    assert (r.action[0], r.throttle[0], r.brake[0]) == (applied, throttle, brake)
    assert not r.intervened[0] and not r.fault[0]
    e = runtime.evaluate_exact(bundled, 100, 20, 20, action).arbitration
    assert (e.action, e.throttle, e.brake) == (Fraction(applied), Fraction(throttle), Fraction(brake))


def test_saturated_gas_is_still_overridden(bundled: CageSpec) -> None:
    """Gas 2.0 (saturated to 1) with TH 0.8: the cage brakes 0.7, throttle 0."""
    r = runtime.evaluate(bundled, [20.0], [25.0], [25.0], [2.0])
    assert r.intervened[0] and r.throttle[0] == 0 and r.brake[0] == pytest.approx(0.7, rel=1e-15)


def test_exact_pass_through(bundled: CageSpec) -> None:
    """In exact arithmetic the policy's rational action passes unchanged."""
    a = Fraction(-123456789, 10**9)
    arb = runtime.evaluate_exact(bundled, 100, 20, 20, a).arbitration
    assert arb.action == a and arb.brake == -a and arb.throttle == 0 and not arb.intervened
