"""Known answers on the bundled spec (Kuutti et al. 2021, eq. (11)-(13)), worked by hand.

The cheapest tests, first: each number below is computed in the comment from
the published cage equations, never by the code under test.
"""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest

from cageverify import runtime
from property_tests import oracle
from property_tests.strategies import BUNDLED, load
from property_tests.tolerance import F64, check_cage

F = Fraction

# (gap [m], v_host [m/s], v_lead [m/s], action) -> (TH brake, TTC brake, applied brake, throttle, intervened)
KNOWN = [
    # TH = 20/25 = 0.8 in (0.5, 1.0]: -0.8 + 1.5 = 0.7; closing 0: TTC = inf, brake 0
    ((F(20), F(25), F(25), F(3, 10)), (F(7, 10), F(0), F(7, 10), F(0), True)),
    # TH = 20/20 = 1.0: -1 + 1.5 = 0.5; TTC = 20/10 = 2 in (1.5, 2.5]: -1 + 1.25 = 0.25
    ((F(20), F(20), F(10), F(0)), (F(1, 2), F(1, 4), F(1, 2), F(0), True)),
    # TH = 5 > 1.6 and TTC = inf: no demand; the policy's gas 0.3 passes
    ((F(100), F(20), F(20), F(3, 10)), (F(0), F(0), F(0), F(3, 10), False)),
    # the policy brakes harder (0.9) than TH = 1.2 demands (-0.6 + 1 = 0.4): it passes
    ((F(24), F(20), F(20), F(-9, 10)), (F(2, 5), F(0), F(9, 10), F(0), False)),
    # contact (gap 0, host at rest): TH = TTC = 0, both cages brake 1
    ((F(0), F(0), F(0), F(1)), (F(1), F(1), F(1), F(0), True)),
    # host at rest, gap 5: TH = TTC = inf, no demand; gas 1 passes
    ((F(5), F(0), F(0), F(1)), (F(0), F(0), F(0), F(1), False)),
    # TH exactly 1.6 (8/5): closed on the right, -0.8 + 1 = 0.2
    ((F(8), F(5), F(5), F(0)), (F(1, 5), F(0), F(1, 5), F(0), True)),
    # TTC exactly 1.0 (a breakpoint): closed on the right, brake 1; TH = 10/20 = 0.5: brake 1
    ((F(10), F(20), F(10), F(1, 2)), (F(1), F(1), F(1), F(0), True)),
    # action -3 saturates to -1: b_pi = 1 dominates TH = 1.0's 0.5
    ((F(20), F(20), F(20), F(-3)), (F(1, 2), F(0), F(1), F(0), False)),
]


@pytest.mark.parametrize(("state", "want"), KNOWN)
def test_bundled_known_answers_exact(state: tuple[Fraction, ...],
                                     want: tuple[Fraction, Fraction, Fraction, Fraction, bool]) -> None:
    """The exact backend gives the hand-computed cage demands and arbitration."""
    ev = runtime.evaluate_exact(BUNDLED, *state)
    th, ttc, brake, throttle, intervened = want
    assert Fraction(ev.cage_brakes["TH"]) == th
    assert Fraction(ev.cage_brakes["TTC"]) == ttc
    assert Fraction(ev.arbitration.brake) == brake
    assert Fraction(ev.arbitration.throttle) == throttle
    assert bool(ev.arbitration.intervened) is intervened


@pytest.mark.parametrize(("state", "want"), KNOWN)
def test_bundled_known_answers_oracle(state: tuple[Fraction, ...],
                                      want: tuple[Fraction, Fraction, Fraction, Fraction, bool]) -> None:
    """The suites' own oracle agrees with the hand computation (it checks the checker)."""
    ex = oracle.evaluate(BUNDLED, *state)
    th, ttc, brake, throttle, intervened = want
    assert (ex.cage_brake["TH"], ex.cage_brake["TTC"]) == (th, ttc)
    assert (ex.arbitration.brake, ex.arbitration.throttle, ex.arbitration.intervened) == (brake, throttle, intervened)


@pytest.mark.parametrize(("state", "want"), KNOWN)
def test_bundled_known_answers_numpy(state: tuple[Fraction, ...],
                                     want: tuple[Fraction, Fraction, Fraction, Fraction, bool]) -> None:
    """The float runtime gives the same answers to within a few ulps."""
    res = runtime.evaluate(BUNDLED, *([float(x)] for x in state))
    th, ttc, brake, throttle, intervened = want
    for got, exact in ((res.cage_brake["TH"][0], th), (res.cage_brake["TTC"][0], ttc),
                       (res.brake[0], brake), (res.throttle[0], throttle)):
        assert abs(Fraction(float(got)) - exact) <= Fraction(1, 2**50)
    assert bool(res.intervened[0]) is intervened


def test_docstring_example() -> None:
    """runtime's doctest, as a test: TH = 0.8 s gives brake 0.7 and an intervention."""
    out = runtime.evaluate(BUNDLED, gap_m=[20.0], v_host_mps=[25.0], v_lead_mps=[25.0], action=[0.3])
    assert (float(out.brake[0]), bool(out.intervened[0])) == (0.7, True)


def test_float_picks_the_adjacent_segment_at_an_unrepresentable_breakpoint() -> None:
    """Tolerance claim 2 at work: 1.6 is not a binary float. With gap = fl(1.6)
    and v_host = 1, the float TH is fl(1.6) = the rounded bound, so the float
    backend is *on* the bound (closed: brake ~0.2), while the exact TH is
    fl(1.6) > 8/5, past the bound (brake 0). The disagreement is the other
    one-sided value, within one rounding of the breakpoint, as claimed."""
    gap = 1.6
    res = runtime.evaluate(BUNDLED, [gap], [1.0], [1.0], [0.0])
    exact_th = Fraction(gap)
    assert exact_th > Fraction(8, 5)
    assert oracle.cage_value(BUNDLED.cage("TH"), exact_th) == 0
    assert abs(float(res.cage_brake["TH"][0]) - 0.2) < 1e-15
    check = check_cage(F64, BUNDLED.cage("TH"), exact_th, float(res.time_headway_s[0]),
                       float(res.cage_brake["TH"][0]))
    assert check.ok and check.adjacent, check.why


STEP_AT_HALF = """
name = "step"
[[cage]]
name = "TH"
metric = "time_headway"
above = 0
segments = [{ upto = 0.5, slope = 0, intercept = 1 }]
"""


def test_representable_breakpoint_is_closed_on_the_right_in_float() -> None:
    """At a breakpoint a float holds exactly (TH = 0.5 = 10/20) the float backend
    applies the closed-right segment, like the exact one; one ulp past it, the next."""
    cages = load(STEP_AT_HALF)
    past = float(np.nextafter(10.0, 11.0))
    res = runtime.evaluate(cages, np.array([10.0, past]), np.array([20.0, 20.0]),
                           np.array([20.0, 20.0]), np.array([0.0, 0.0]))
    assert res.cage_brake["TH"].tolist() == [1.0, 0.0]
    assert runtime.cage_curve(cages.cage("TH"), [0.5, float(np.nextafter(0.5, 1.0))]).tolist() == [1.0, 0.0]
