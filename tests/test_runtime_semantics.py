"""The runtime's semantics at the corners the paper leaves open, and known answers
computed by hand from the paper's equations (PAPER.md, eq. (11)-(13)).

Every check runs twice: the batched numpy runtime (``runtime.evaluate``) and the
exact rational evaluator (``runtime.evaluate_exact``)."""

from __future__ import annotations

import doctest
import math
from fractions import Fraction
from typing import Any

import numpy as np
import pytest

from cageverify import runtime
from cageverify import spec as specmod
from cageverify.spec import CageSpec, Metric
from tests.conftest import TTC_SEGMENTS, cage_toml, ref_demand, segment, spec_toml

F = Fraction
INF = math.inf
NAN = math.nan

#: the paper's cages, but braking 3/10 (TH) and 1/4 (TTC) past the last bound and at +inf,
#: so that "brakes `above`" is visible (the paper's `above` is 0)
ABOVE = specmod.loads(spec_toml([
    cage_toml(above="0.3"),
    cage_toml('"TTC"', '"time_to_collision"', "0.25", TTC_SEGMENTS),
]), "above.toml")

#: staircases with a jump at every bound, so each breakpoint's owner is visible
STAIRS = specmod.loads(spec_toml([
    cage_toml(segments=[segment("1", "0", "0.9"), segment("2", "0", "0.6"), segment("3", "0", "0.3")]),
    cage_toml('"TTC"', '"time_to_collision"', "0",
              [segment("1", "0", "0.9"), segment("2", "0", "0.6"), segment("3", "0", "0.3")]),
]), "stairs.toml")


def np1(spec: CageSpec, gap: float, v_host: float, v_lead: float, action: float) -> dict[str, Any]:
    """One sample through the numpy runtime, as plain Python values."""
    r = runtime.evaluate(spec, [gap], [v_host], [v_lead], [action])
    out: dict[str, Any] = {k: float(getattr(r, k)[0]) for k in
                           ("time_headway_s", "time_to_collision_s", "demand", "throttle", "brake", "action")}
    out.update({k: bool(getattr(r, k)[0]) for k in ("intervened", "fault")})
    out.update({f"cage:{k}": float(v[0]) for k, v in r.cage_brake.items()})
    return out


def ex1(spec: CageSpec, gap: object, v_host: object, v_lead: object, action: object) -> dict[str, Any]:
    """One sample through the exact evaluator; metrics as Fraction or None (+inf)."""
    ev = runtime.evaluate_exact(spec, gap, v_host, v_lead, action)
    th, ttc = ev.metrics[Metric.TIME_HEADWAY], ev.metrics[Metric.TIME_TO_COLLISION]
    arb = ev.arbitration
    out: dict[str, Any] = {
        "th": None if th.infinite else th.value, "ttc": None if ttc.infinite else ttc.value,
        "demand": arb.demand, "throttle": arb.throttle, "brake": arb.brake, "action": arb.action,
        "intervened": arb.intervened, "fault": ev.fault,
    }
    out.update({f"cage:{k}": v for k, v in ev.cage_brakes.items()})
    return out


# ---------------------------------------------------------------- TH at v_host <= 0


@pytest.mark.parametrize("v_host", [0.0, -0.0, -5.0, -1e-300, -40.0])
def test_host_not_moving_forward_th_is_inf(v_host: float) -> None:
    """v_host <= 0 (and a positive gap) gives TH = +inf, so the TH cage brakes `above`.
    The lead reverses towards the host (v_lead = v_host - 4) so that TTC stays finite
    (gap 20 m / 4 m/s = 5 s: TTC brake `above` too, for a different reason)."""
    v_lead = v_host - 4.0
    r = np1(ABOVE, 20.0, v_host, v_lead, 0.0)
    assert r["time_headway_s"] == INF
    assert r["time_to_collision_s"] == pytest.approx(5.0, rel=1e-15)
    assert r["cage:TH"] == 0.3
    assert r["fault"] is False
    e = ex1(ABOVE, 20, v_host, v_lead, 0)
    assert e["th"] is None
    assert e["ttc"] is not None and abs(e["ttc"] - 5) < F(1, 10**12)
    assert e["cage:TH"] == F(3, 10)


def test_host_not_moving_bundled_th_brake_is_zero(bundled: CageSpec) -> None:
    """With the paper's cages a stopped host with a positive gap gets no TH braking."""
    r = np1(bundled, 3.0, 0.0, 0.0, 0.5)
    assert r["time_headway_s"] == INF
    assert r["time_to_collision_s"] == INF
    assert r["cage:TH"] == 0.0 and r["cage:TTC"] == 0.0
    assert r["intervened"] is False
    assert r["throttle"] == 0.5


def test_tiny_positive_speed_gives_huge_finite_th(bundled: CageSpec) -> None:
    """A host creeping forward (1e-300 m/s) has a huge TH: no braking, and no fault
    even though gap / v overflows float64 to inf."""
    r = np1(bundled, 1e10, 1e-300, 0.0, 0.0)
    assert r["time_headway_s"] == INF
    assert r["fault"] is False
    assert r["cage:TH"] == 0.0
    e = ex1(bundled, 10**10, 1e-300, 0, 0)
    assert e["th"] is not None and e["th"] > 10**309
    assert e["cage:TH"] == 0


# ---------------------------------------------------------------- contact


@pytest.mark.parametrize("gap", [0.0, -0.0, -1e-300, -1.0, -1e300])
@pytest.mark.parametrize(("v_host", "v_lead"), [(25.0, 25.0), (0.0, 10.0), (-3.0, 5.0), (30.0, 10.0)])
@pytest.mark.parametrize("action", [1.0, 0.0, -0.5])
def test_contact_is_full_braking(gap: float, v_host: float, v_lead: float, action: float) -> None:
    """gap <= 0 is contact: TH = TTC = 0 whatever the speeds, every cage brakes 1,
    the arbiter applies brake 1 and throttle 0 (overriding any action above -1)."""
    for spec in (ABOVE, STAIRS):
        r = np1(spec, gap, v_host, v_lead, action)
        assert r["time_headway_s"] == 0.0 and r["time_to_collision_s"] == 0.0
        expected_cage = {"TH": 1.0, "TTC": 1.0} if spec is ABOVE else {"TH": 0.9, "TTC": 0.9}
        assert {k: r[f"cage:{k}"] for k in ("TH", "TTC")} == expected_cage
    r = np1(ABOVE, gap, v_host, v_lead, action)
    assert (r["demand"], r["brake"], r["throttle"], r["action"]) == (1.0, 1.0, 0.0, -1.0)
    assert r["intervened"] is True and r["fault"] is False
    e = ex1(ABOVE, gap, v_host, v_lead, action)
    assert e["th"] == 0 and e["ttc"] == 0
    assert (e["cage:TH"], e["cage:TTC"], e["brake"], e["throttle"]) == (1, 1, 1, 0)
    assert e["intervened"] is True


def test_contact_with_policy_full_brake_is_not_an_intervention(bundled: CageSpec) -> None:
    """At contact a policy already braking fully (a = -1) is not overridden: the
    demand 1 does not exceed b_pi = 1."""
    r = np1(bundled, 0.0, 10.0, 5.0, -1.0)
    assert r["brake"] == 1.0 and r["throttle"] == 0.0 and r["action"] == -1.0
    assert r["intervened"] is False


# ---------------------------------------------------------------- opening / constant gap


@pytest.mark.parametrize("v_lead", [20.0, 20.5, 40.0])
def test_opening_or_constant_gap_ttc_is_inf(bundled: CageSpec, v_lead: float) -> None:
    """v_host <= v_lead (gap constant or opening) gives TTC = +inf and TTC brake
    `above`: 0 with the paper's cages, 1/4 with the ABOVE variant."""
    r = np1(bundled, 50.0, 20.0, v_lead, 0.2)
    assert r["time_to_collision_s"] == INF
    assert r["time_headway_s"] == 2.5
    assert r["cage:TTC"] == 0.0
    assert r["intervened"] is False and r["throttle"] == 0.2
    assert np1(ABOVE, 50.0, 20.0, v_lead, 0.2)["cage:TTC"] == 0.25
    e = ex1(bundled, 50, 20, v_lead, F(1, 5))
    assert e["ttc"] is None and e["cage:TTC"] == 0
    assert ex1(ABOVE, 50, 20, v_lead, 0)["cage:TTC"] == F(1, 4)


def test_closing_gap_ttc_is_finite(bundled: CageSpec) -> None:
    """Just closing (v_host a hair above v_lead) gives a large finite TTC."""
    r = np1(bundled, 50.0, 20.0 + 2**-40, 20.0, 0.0)
    assert math.isfinite(r["time_to_collision_s"]) and r["time_to_collision_s"] > 1e12
    e = ex1(bundled, 50, 20 + 2**-40, 20, 0)
    assert e["ttc"] == F(50) / F(2**-40)


# ---------------------------------------------------------------- faults


_FIELDS = ("gap", "v_host", "v_lead", "action")


@pytest.mark.parametrize("bad", [NAN, INF, -INF], ids=["nan", "inf", "-inf"])
@pytest.mark.parametrize("where", _FIELDS)
def test_non_finite_input_is_a_fault(bundled: CageSpec, where: str, bad: float) -> None:
    """NaN or +-inf in any input is a fault: every cage brakes 1, the arbiter applies
    brake 1, throttle 0 and counts it as an intervention. The same state with
    finite inputs is quiet (gap 100 m at 20 m/s, constant gap, gas 0.5)."""
    base = {"gap": 100.0, "v_host": 20.0, "v_lead": 20.0, "action": 0.5}
    quiet = np1(bundled, *base.values())
    assert quiet["fault"] is False and quiet["intervened"] is False and quiet["throttle"] == 0.5
    args = list((base | {where: bad}).values())
    r = np1(bundled, *args)
    assert r["fault"] is True and r["intervened"] is True
    assert (r["brake"], r["throttle"], r["demand"], r["action"]) == (1.0, 0.0, 1.0, -1.0)
    assert r["cage:TH"] == 1.0 and r["cage:TTC"] == 1.0
    e = ex1(bundled, *args)
    assert e["fault"] is True and e["intervened"] is True
    assert (e["brake"], e["throttle"], e["cage:TH"], e["cage:TTC"]) == (1, 0, 1, 1)


def test_every_input_nan_is_a_fault(bundled: CageSpec) -> None:
    """All four inputs NaN: still full braking, nothing NaN in the commands."""
    r = np1(bundled, NAN, NAN, NAN, NAN)
    assert r["fault"] and r["brake"] == 1.0 and r["throttle"] == 0.0 and r["action"] == -1.0


def test_fault_lane_does_not_leak_into_neighbours(bundled: CageSpec) -> None:
    """A NaN in one sample of a batch changes only that sample."""
    gap = np.array([100.0, NAN, 100.0])
    r = runtime.evaluate(bundled, gap, [20.0] * 3, [20.0] * 3, [0.5] * 3)
    assert r.fault.tolist() == [False, True, False]
    assert r.throttle.tolist() == [0.5, 0.0, 0.5]
    assert r.brake.tolist() == [0.0, 1.0, 0.0]


# ---------------------------------------------------------------- known answers


#: (gap [m], v_host [m/s], TH [s], TH brake) by hand from eq. (11); v_lead = v_host so TTC = inf
TH_TABLE = [
    (20.0, 25.0, F(4, 5), F(7, 10)),      # the paper's example: -0.8 + 1.5
    (2.5, 10.0, F(1, 4), F(1)),           # TH <= 0.5: 1
    (5.0, 10.0, F(1, 2), F(1)),           # breakpoint 0.5 belongs to (-inf, 0.5]
    (7.5, 10.0, F(3, 4), F(3, 4)),        # -0.75 + 1.5
    (10.0, 10.0, F(1), F(1, 2)),          # breakpoint 1.0: -1 + 1.5 (= -0.5 + 1 too)
    (12.0, 10.0, F(6, 5), F(2, 5)),       # -0.6 + 1
    (15.0, 10.0, F(3, 2), F(1, 4)),       # -0.75 + 1
    (16.0, 10.0, F(8, 5), F(1, 5)),       # breakpoint 1.6 belongs to (1.0, 1.6]: 0.2, not 0
    (17.0, 10.0, F(17, 10), F(0)),        # TH > 1.6: 0
    (50.0, 25.0, F(2), F(0)),
    (0.0, 25.0, F(0), F(1)),              # contact
]


@pytest.mark.parametrize(("gap", "v_host", "th", "brake"), TH_TABLE)
def test_th_known_answers(bundled: CageSpec, gap: float, v_host: float, th: Fraction,
                          brake: Fraction) -> None:
    """TH = gap / v_host and the TH brake of eq. (11), numpy (to 1 ulp) and exact."""
    r = np1(bundled, gap, v_host, v_host, 0.0)
    assert r["time_headway_s"] == pytest.approx(float(th), rel=1e-15, abs=0)
    assert r["cage:TH"] == pytest.approx(float(brake), rel=1e-15, abs=1e-16)
    assert r["cage:TTC"] == (1.0 if gap <= 0 else 0.0)
    assert r["brake"] == pytest.approx(float(brake), rel=1e-15, abs=1e-16)
    assert r["intervened"] is (brake > 0)
    e = ex1(bundled, gap, v_host, v_host, 0)
    assert e["th"] == th
    assert e["cage:TH"] == brake
    assert e["demand"] == ref_demand(bundled, F(gap), F(v_host), F(v_host))


#: (gap [m], TTC [s], TTC brake) by hand from eq. (12), closing speed 4 m/s with
#: the host stopped (TH = inf) so that the demand is the TTC cage's alone
TTC_TABLE = [
    (2.0, F(1, 2), F(1)),          # TTC <= 1: 1
    (4.0, F(1), F(1)),             # breakpoint 1.0 belongs to (-inf, 1.0]
    (4.8, F(6, 5), F(4, 5)),       # -1.2 + 2
    (5.0, F(5, 4), F(3, 4)),       # -1.25 + 2
    (6.0, F(3, 2), F(1, 2)),       # breakpoint 1.5: -1.5 + 2 (= -0.75 + 1.25 too)
    (7.2, F(9, 5), F(7, 20)),      # -0.9 + 1.25
    (8.0, F(2), F(1, 4)),          # -1 + 1.25
    (10.0, F(5, 2), F(0)),         # breakpoint 2.5: -1.25 + 1.25
    (12.0, F(3), F(0)),            # TTC > 2.5: 0
]


@pytest.mark.parametrize(("gap", "ttc", "brake"), TTC_TABLE)
def test_ttc_known_answers(bundled: CageSpec, gap: float, ttc: Fraction, brake: Fraction) -> None:
    """TTC = gap / (v_host - v_lead) and the TTC brake of eq. (12)."""
    r = np1(bundled, gap, 0.0, -4.0, 0.0)
    assert r["time_headway_s"] == INF
    assert r["time_to_collision_s"] == pytest.approx(float(ttc), rel=1e-15, abs=0)
    assert r["cage:TTC"] == pytest.approx(float(brake), rel=1e-15, abs=1e-15)
    assert r["demand"] == r["cage:TTC"]
    e = ex1(bundled, F(str(gap)), 0, -4, 0)
    assert e["ttc"] == ttc
    assert e["cage:TTC"] == brake
    assert e["demand"] == brake


def test_demand_is_the_larger_cage(bundled: CageSpec) -> None:
    """b = max(b_TH, b_TTC): gap 30 m, host 25 m/s, lead 10 m/s gives TH = 1.2
    (b_TH = 0.4) and TTC = 2.0 (b_TTC = 0.25)."""
    e = ex1(bundled, 30, 25, 10, 0)
    assert (e["th"], e["ttc"]) == (F(6, 5), F(2))
    assert (e["cage:TH"], e["cage:TTC"], e["demand"]) == (F(2, 5), F(1, 4), F(2, 5))
    r = np1(bundled, 30.0, 25.0, 10.0, 0.0)
    assert r["demand"] == pytest.approx(0.4, rel=1e-15)
    # and the other way round: TH = 2.0 (0), TTC = 1.25 (0.75)
    e = ex1(bundled, 25, F(25, 2), F(-15, 2), 0)
    assert (e["th"], e["ttc"], e["demand"]) == (F(2), F(5, 4), F(3, 4))


# ---------------------------------------------------------------- breakpoints


@pytest.mark.parametrize(("bound", "at", "above"), [
    (1.0, 0.9, 0.6), (2.0, 0.6, 0.3), (3.0, 0.3, 0.0),
])
def test_breakpoint_belongs_to_the_segment_on_its_left(bound: float, at: float, above: float) -> None:
    """Segment i covers (upto[i-1], upto[i]]: at a bound and just below it the cage
    brakes with the segment ending there; one float (numpy) or 1e-12 (exact) above
    it, with the next one."""
    for name in ("TH", "TTC"):  # v_host 1, v_lead 0: TH = TTC = gap
        assert np1(STAIRS, bound, 1.0, 0.0, 0.0)[f"cage:{name}"] == at
        assert np1(STAIRS, float(np.nextafter(bound, INF)), 1.0, 0.0, 0.0)[f"cage:{name}"] == above
        assert np1(STAIRS, float(np.nextafter(bound, -INF)), 1.0, 0.0, 0.0)[f"cage:{name}"] == at
        e_at = ex1(STAIRS, F(bound), 1, 0, 0)[f"cage:{name}"]
        e_up = ex1(STAIRS, F(bound) + F(1, 10**12), 1, 0, 0)[f"cage:{name}"]
        assert (e_at, e_up) == (F(str(at)), F(str(above)))


def test_first_segment_is_open_to_minus_infinity() -> None:
    """The first segment covers (-inf, upto[0]]: small metrics, including 0 at
    contact, use it."""
    assert np1(STAIRS, 1e-9, 1.0, 0.0, 0.0)["cage:TH"] == 0.9
    assert ex1(STAIRS, 0, 1, 0, 0)["cage:TTC"] == F(9, 10)


def test_th_jump_at_1_6(bundled: CageSpec) -> None:
    """Eq. (11) jumps at TH = 1.6: exactly there b_TH = 0.2, just above it 0."""
    assert np1(bundled, 16.0, 10.0, 10.0, 0.0)["cage:TH"] == pytest.approx(0.2, rel=1e-15)
    assert np1(bundled, float(np.nextafter(16.0, INF)), 10.0, 10.0, 0.0)["cage:TH"] == 0.0
    assert ex1(bundled, 16, 10, 10, 0)["cage:TH"] == F(1, 5)
    assert ex1(bundled, F(16) + F(1, 10**15), 10, 10, 0)["cage:TH"] == 0


# ---------------------------------------------------------------- arbitration known answers


def test_policy_braking_harder_is_kept(bundled: CageSpec) -> None:
    """TH 0.8 demands 0.7; a policy braking 0.9 already exceeds it and passes."""
    r = np1(bundled, 20.0, 25.0, 25.0, -0.9)
    assert (r["brake"], r["throttle"], r["action"], r["intervened"]) == (0.9, 0.0, -0.9, False)
    e = ex1(bundled, 20, 25, 25, F(-9, 10))
    assert (e["brake"], e["action"], e["intervened"]) == (F(9, 10), F(-9, 10), False)


def test_policy_braking_exactly_the_demand_is_not_overridden(bundled: CageSpec) -> None:
    """b_pi equal to the demand is not "more": no intervention (exact 7/10 = 7/10)."""
    e = ex1(bundled, 20, 25, 25, F(-7, 10))
    assert e["demand"] == F(7, 10)
    assert e["intervened"] is False
    assert e["action"] == F(-7, 10)


def test_gas_is_overridden_by_a_cage(bundled: CageSpec) -> None:
    """The runtime docstring example: TH 0.8 and gas 0.3 give brake 0.7, throttle 0."""
    r = np1(bundled, 20.0, 25.0, 25.0, 0.3)
    assert r["brake"] == 0.7 and r["throttle"] == 0.0 and r["action"] == -0.7
    assert r["intervened"] is True
    e = ex1(bundled, 20, 25, 25, F(3, 10))
    assert (e["brake"], e["throttle"], e["action"]) == (F(7, 10), 0, F(-7, 10))


# ---------------------------------------------------------------- shapes and types


def test_shapes_are_kept_and_broadcast(bundled: CageSpec) -> None:
    """2-D inputs give 2-D outputs; scalars broadcast against arrays."""
    gap = np.array([[20.0, 0.0, 100.0], [16.0, 17.0, 5.0]])
    r = runtime.evaluate(bundled, gap, 10.0, 10.0, 0.0)
    for f in ("time_headway_s", "time_to_collision_s", "demand", "throttle", "brake", "action",
              "intervened", "fault"):
        assert getattr(r, f).shape == (2, 3), f
    assert r.cage_brake["TH"].shape == (2, 3)
    assert r.intervened.dtype == np.bool_ and r.fault.dtype == np.bool_
    assert r.brake[1, 0] == pytest.approx(0.2)


def test_large_batch_spans_chunks(bundled: CageSpec) -> None:
    """A batch longer than runtime.CHUNK gives each sample its own answer."""
    n = runtime.CHUNK * 2 + 3
    gap = np.full(n, 100.0)
    gap[runtime.CHUNK] = 0.0  # contact in the second chunk only
    r = runtime.evaluate(bundled, gap, np.full(n, 20.0), np.full(n, 20.0), np.zeros(n))
    assert int(r.intervened.sum()) == 1 and bool(r.intervened[runtime.CHUNK])


def test_empty_batch(bundled: CageSpec) -> None:
    """An empty batch gives empty results."""
    r = runtime.evaluate(bundled, np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0))
    assert r.brake.shape == (0,) and r.intervened.shape == (0,)


def test_numpy_float32_stays_float32(bundled: CageSpec) -> None:
    """float32 arrays in give float32 out; Python lists are float64."""
    x = np.array([20.0, 0.0], dtype=np.float32)
    r = runtime.evaluate(bundled, x, x + 5, x + 5, np.zeros(2, np.float32))
    assert r.brake.dtype == np.float32 and r.cage_brake["TH"].dtype == np.float32
    assert runtime.evaluate(bundled, [20.0], [25.0], [25.0], [0.0]).brake.dtype == np.float64


def test_exact_evaluator_is_exact(bundled: CageSpec) -> None:
    """Floats enter the exact evaluator exactly (0.1 is the double, not 1/10) and
    results are Fractions."""
    e = ex1(bundled, 0.1, 0.1, 0.1, 0)
    assert e["th"] == 1 and isinstance(e["th"], Fraction)
    e = ex1(bundled, F(1, 3), F(1, 2), F(1, 2), 0)
    assert e["th"] == F(2, 3) and e["cage:TH"] == F(-2, 3) + F(3, 2)


def test_runtime_doctest() -> None:
    """The example in cageverify.runtime's docstring still holds."""
    result = doctest.testmod(runtime, verbose=False)
    assert result.attempted > 0 and result.failed == 0
