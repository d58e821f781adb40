"""Known answers of the host dynamics, worked by hand from the documented equations.

Every expected number below is computed in the comment beside it from equations
(1)-(9) of :mod:`cageverify.sim.dynamics` and the default
:class:`~cageverify.sim.dynamics.VehicleParams`, in exact decimals, never by the
code under test (after ad-rss-lib's known-answer tests). The step is run through
:class:`~cageverify.ops.ExactOps`, so the comparison is exact equality.

Constants of the default car used throughout:

* g = 9.81 m/s^2, dt = 0.04 s, tau = 0.2 s, so dt / tau = 0.2
* k_aero = 0.5 * 1.225 * 0.30 * 2.2 / 1500 = 0.40425 / 1500 = 0.0002695 1/m
* rolling resistance c_rr g = 0.012 * 9.81 = 0.11772 m/s^2 (only while moving)
* F_max / m = 6000 / 1500 = 4 m/s^2; P_max / m = 110000 / 1500 = 220/3 W/kg
"""

from __future__ import annotations

import dataclasses
import math
from fractions import Fraction

import numpy as np
import pytest

from cageverify.ops import ExactOps, NumpyOps
from cageverify.sim.dynamics import VehicleParams, VehicleState, collided, step

F = Fraction
EXACT = ExactOps()
P = VehicleParams()

K_AERO = F("0.0002695")  # [1/m] 0.40425 / 1500
ROLL = F("0.11772")  # [m/s^2] 0.012 * 9.81


def run(gap: str | int, v: str | int, a: str | int, v_lead: str | int, throttle: str | int, brake: str | int,
        a_lead: str | int, mu: str | int, params: VehicleParams = P) -> VehicleState[Fraction]:
    """One exact step from decimal text (so that 0.04 is 1/25, not a binary float)."""
    return step(EXACT, VehicleState(F(gap), F(v), F(a), F(v_lead)), F(throttle), F(brake), F(a_lead), F(mu), params)


# ---------------------------------------------------------------- constants


def test_aero_coefficient_known_answer() -> None:
    """k_aero in (3): 0.5 rho Cd A / m = 0.5 * 1.225 * 0.30 * 2.2 / 1500 = 0.0002695 1/m."""
    assert P.aero_coefficient_per_m == K_AERO
    assert P.dt_s == F(1, 25)
    assert P.dt_s / P.actuator_lag_s == F(1, 5)


# ---------------------------------------------------------------- braking


def test_full_brake_mu_half_from_20_mps() -> None:
    """Full brake at mu = 0.5 from 20 m/s behind a lead at 20 m/s, gap 40 m, a = 0.

    (2) a_brake = 1 * 0.5 * 9.81 = 4.905
    (3) a_res   = 0.0002695 * 400 + 0.11772 = 0.1078 + 0.11772 = 0.22552
    (4) a_cmd   = 0 - 4.905 - 0.22552 = -5.13052
    (5) a'      = 0 + 0.2 * (-5.13052 - 0) = -1.026104
    (6) -v / dt = -500: no clamp
    (7) v'      = 20 - 1.026104 * 0.04 = 20 - 0.04104416 = 19.95895584
    (8) v_l'    = 20 + 0 = 20
    (9) gap'    = 40 + 0.02 * ((20 + 20) - (20 + 19.95895584)) = 40 + 0.02 * 0.04104416
                = 40.0008208832
    """
    nxt = run(40, 20, 0, 20, 0, 1, 0, "0.5")
    a_cmd = -(F("0.5") * F("9.81")) - K_AERO * 400 - F("0.012") * F("9.81")
    assert a_cmd == F("-5.13052")
    assert nxt.a_host_mps2 == F("0.2") * a_cmd == F("-1.026104")
    assert nxt.v_host_mps == F("19.95895584")
    assert nxt.v_lead_mps == 20
    assert nxt.gap_m == F("40.0008208832")


def test_brake_lag_continues_from_current_acceleration() -> None:
    """Half brake, mu = 1, v = 10, a = -2 already, lead 12 m/s, gap 30 m.

    (2) a_brake = 0.5 * 9.81 = 4.905
    (3) a_res   = 0.0002695 * 100 + 0.11772 = 0.02695 + 0.11772 = 0.14467
    (4) a_cmd   = -4.905 - 0.14467 = -5.04967
    (5) a'      = -2 + 0.2 * (-5.04967 + 2) = -2 - 0.609934 = -2.609934
    (7) v'      = 10 - 0.10439736 = 9.89560264
    (9) gap'    = 30 + 0.02 * (24 - 19.89560264) = 30 + 0.0820879472 = 30.0820879472
    """
    nxt = run(30, 10, -2, 12, 0, "0.5", 0, 1)
    assert nxt.a_host_mps2 == F("-2.609934")
    assert nxt.v_host_mps == F("9.89560264")
    assert nxt.gap_m == F("30.0820879472")


# ---------------------------------------------------------------- driving


def test_full_throttle_power_limited_at_30_mps() -> None:
    """Full throttle at 30 m/s, mu = 1, a = 0: the power limit binds in (1).

    (1) min(4, (220/3) / 30 = 22/9 = 2.444..., 9.81) = 22/9
    (3) a_res = 0.0002695 * 900 + 0.11772 = 0.24255 + 0.11772 = 0.36027
    (5) a'    = 0.2 * (22/9 - 0.36027) = 22/45 - 0.072054
    (7) v'    = 30 + 0.04 * a' = 30 + 88/4500 - 0.00288216
    """
    nxt = run(60, 30, 0, 30, 1, 0, 0, 1)
    assert nxt.a_host_mps2 == F(22, 45) - F("0.072054")
    assert nxt.v_host_mps == 30 + F(88, 4500) - F("0.00288216")


def test_full_throttle_force_limited_at_low_speed() -> None:
    """Full throttle at 1.5 m/s, mu = 1, a = 0: the force limit binds in (1).

    (1) min(4, (220/3) / 1.5 = 48.9, 9.81) = 4
    (3) a_res = 0.0002695 * 2.25 + 0.11772 = 0.000606375 + 0.11772 = 0.118326375
    (5) a'    = 0.2 * (4 - 0.118326375) = 0.776334725
    (7) v'    = 1.5 + 0.031053389 = 1.531053389
    """
    nxt = run(10, "1.5", 0, "1.5", 1, 0, 0, 1)
    assert nxt.a_host_mps2 == F("0.776334725")
    assert nxt.v_host_mps == F("1.531053389")


def test_full_throttle_friction_limited_from_rest() -> None:
    """Full throttle from rest on ice-like mu = 0.3, lead at rest, gap 5 m.

    (1) v_P floor: max(0, 1) = 1, so power gives 220/3; min(4, 73.3, 0.3 * 9.81 = 2.943) = 2.943
    (3) a_res = 0 (no drag at rest, no rolling while not moving)
    (5) a'    = 0.2 * 2.943 = 0.5886; (6) -0/dt = 0: no clamp
    (7) v'    = 0.5886 * 0.04 = 0.023544
    (9) gap'  = 5 + 0.02 * (0 - 0.023544) = 5 - 0.00047088 = 4.99952912
    """
    nxt = run(5, 0, 0, 0, 1, 0, 0, "0.3")
    assert nxt.a_host_mps2 == F("0.5886")
    assert nxt.v_host_mps == F("0.023544")
    assert nxt.gap_m == F("4.99952912")


def test_partial_throttle_known_answer() -> None:
    """Throttle 0.5 at 10 m/s, a = 1, mu = 0.7, lead 10 m/s, gap 20 m.

    (1) min(4, 22/3 = 7.33, 6.867) = 4, a_drive = 2
    (3) a_res = 0.02695 + 0.11772 = 0.14467
    (5) a'    = 1 + 0.2 * (1.85533 - 1) = 1.171066
    (7) v'    = 10 + 0.04684264 = 10.04684264
    (9) gap'  = 20 + 0.02 * (20 - 20.04684264) = 20 - 0.0009368528 = 19.9990631472
    """
    nxt = run(20, 10, 1, 10, "0.5", 0, 0, "0.7")
    assert nxt.a_host_mps2 == F("1.171066")
    assert nxt.v_host_mps == F("10.04684264")
    assert nxt.gap_m == F("19.9990631472")


# ---------------------------------------------------------------- stopping


def test_stop_clamp_stops_exactly_at_zero() -> None:
    """Full brake at 0.01 m/s with a = -5, mu = 1: (6) clamps to -v/dt = -0.25, so v' = 0 exactly.

    (5) a_lag = -5 + 0.2 * (-9.81 - 0.0002695 * 0.0001 - 0.11772 + 5) = -5.98554400539
    (6) a'    = max(-5.98554400539, -0.01 / 0.04 = -0.25) = -0.25
    (7) v'    = max(0.01 - 0.25 * 0.04, 0) = 0
    """
    nxt = run(10, "0.01", -5, 0, 0, 1, 0, 1)
    assert nxt.a_host_mps2 == F(-1, 4)
    assert nxt.v_host_mps == 0


@pytest.mark.parametrize(("a0", "brake"), [("0", "1"), ("-3", "1"), ("-9", "0.2"), ("0", "0")])
def test_stopped_car_stays_stopped(a0: str, brake: str) -> None:
    """A stopped car braking (or coasting) is held: (6) a' = max(a_lag, 0) = 0, v' = 0.

    With a = -3 and full brake at mu = 1: a_lag = -3 + 0.2 * (-9.81 + 3) = -4.362, clamped to 0.
    The gap then changes only with the lead: gap' = 7 + 0.02 * (2 * 3) = 7.12 for a lead at 3 m/s.
    """
    s = VehicleState(F(7), F(0), F(a0), F(3))
    for k in range(200):
        s = step(EXACT, s, F(0), F(brake), F(0), F(1), P)
        assert s.v_host_mps == 0
        assert s.a_host_mps2 == 0
        if k == 0:
            assert s.gap_m == F("7.12")
    assert s.gap_m == 7 + 200 * F("0.12")


def test_speed_never_negative_numpy_random() -> None:
    """(6)-(7) on 20 000 random states: v' >= 0, v_l' >= 0 and a' >= -v/dt, always."""
    rng = np.random.default_rng(20240611)
    n = 20_000
    ops = NumpyOps()
    s = VehicleState(rng.uniform(0, 80, n), rng.uniform(0, 2, n) * (rng.random(n) < 0.7), rng.uniform(-12, 4, n),
              rng.uniform(0, 2, n))
    nxt = step(ops, s, rng.uniform(0, 1, n) * (rng.random(n) < 0.3), rng.uniform(0, 1, n),
               rng.uniform(-12, 2, n), rng.uniform(0.05, 1.2, n), P)
    assert (nxt.v_host_mps >= 0).all()
    assert (nxt.v_lead_mps >= 0).all()
    assert (nxt.a_host_mps2 >= -s.v_host_mps / float(P.dt_s) - 1e-12).all()


# ---------------------------------------------------------------- the lead


def test_lead_deceleration_limited_by_friction() -> None:
    """(8): a lead asking for -12 m/s^2 at mu = 0.4 gets max(-12, -3.924) = -3.924.

    v_l' = 20 - 3.924 * 0.04 = 20 - 0.15696 = 19.84304
    The host is at rest (no drag, no rolling resistance, a = 0), so
    gap' = 50 + 0.02 * ((20 + 19.84304) - 0) = 50 + 0.7968608 = 50.7968608.
    """
    nxt = run(50, 0, 0, 20, 0, 0, -12, "0.4")
    assert nxt.v_lead_mps == F("19.84304")
    assert nxt.v_host_mps == 0
    assert nxt.gap_m == F("50.7968608")


def test_lead_deceleration_within_friction_is_unchanged() -> None:
    """(8): -6 m/s^2 at mu = 0.8 (limit -7.848) passes: v_l' = 25 - 0.24 = 24.76.
    Positive accelerations are never limited: +2 at mu = 0.1 gives 25.08."""
    assert run(50, 0, 0, 25, 0, 0, -6, "0.8").v_lead_mps == F("24.76")
    assert run(50, 0, 0, 25, 0, 0, 2, "0.1").v_lead_mps == F("25.08")


def test_lead_stops_at_zero() -> None:
    """(8): a lead at 0.1 m/s braking at -6 stops: max(0.1 - 0.24, 0) = 0, never negative.
    (9) gap' = 10 + 0.02 * (0.1 + 0 - 0 - 0) = 10.002."""
    nxt = run(10, 0, 0, "0.1", 0, 1, -6, 1)
    assert nxt.v_lead_mps == 0
    assert nxt.gap_m == F("10.002")


def test_collided_is_gap_not_positive() -> None:
    """collided(): gap <= 0 is contact; a positive gap is not."""
    assert collided(EXACT, VehicleState(F(0), F(1), F(0), F(0)))
    assert collided(EXACT, VehicleState(F(-1, 10**9), F(1), F(0), F(0)))
    assert not collided(EXACT, VehicleState(F(1, 10**9), F(1), F(0), F(0)))


def test_emergency_stop_distance_bounds() -> None:
    """Full brake from 20 m/s at mu = 0.5 (float64: exact rationals grow too fast
    through v^2 over a hundred steps). The host comes to rest exactly (v = 0,
    a = 0) and its braking distance lies between two hand bounds:

    * lower: the largest deceleration ever possible is a_brake + a_res at 20 m/s
      = 5.13052, so d >= 20^2 / (2 * 5.13052) = 38.98 m;
    * upper: the deceleration is at least mu g = 4.905 once the lag has settled,
      which takes about tau = 0.2 s at up to 20 m/s (4 m), so
      d <= 20^2 / (2 * 4.905) + 4 = 40.77 + 4 = 44.77 m.
    """
    ops = NumpyOps()
    s = VehicleState(np.array([200.0]), np.array([20.0]), np.array([0.0]), np.array([0.0]))
    travelled = 0.0
    for _ in range(400):
        nxt = step(ops, s, np.zeros(1), np.ones(1), np.zeros(1), np.full(1, 0.5), P)
        travelled += float((s.v_host_mps[0] + nxt.v_host_mps[0]) * 0.04 / 2)
        s = nxt
    assert s.v_host_mps[0] == 0.0
    assert s.a_host_mps2[0] == 0.0
    assert 38.98 <= travelled <= 44.77
    assert abs(float(s.gap_m[0]) - (200 - travelled)) < 1e-9


# ---------------------------------------------------------------- backends


def test_numpy_agrees_with_exact_on_random_states() -> None:
    """The float64 step equals the exact step to rounding on 300 random states
    (a wrong branch or coefficient would be off by far more than 1e-9)."""
    rng = np.random.default_rng(7)
    n = 300
    gap = rng.uniform(0.1, 120, n)
    v = rng.uniform(0, 45, n)
    v[:30] = 0.0  # at rest: the rolling-resistance and stop-clamp branches
    v[30:60] = rng.uniform(0, 0.3, 30)  # nearly stopped: the clamp (6) binds under braking
    a = rng.uniform(-9, 4, n)
    v_lead = rng.uniform(0, 45, n)
    v_lead[60:80] = rng.uniform(0, 0.2, 20)  # the lead's floor in (8)
    throttle = np.where(rng.random(n) < 0.5, rng.uniform(0, 1, n), 0.0)
    brake = np.where(throttle == 0, rng.uniform(0, 1, n), 0.0)
    a_lead = rng.uniform(-12, 3, n)
    mu = rng.uniform(0.1, 1.2, n)
    got = step(NumpyOps(), VehicleState(gap, v, a, v_lead), throttle, brake, a_lead, mu, P)
    for i in range(n):
        want = step(EXACT, VehicleState(F(gap[i]), F(v[i]), F(a[i]), F(v_lead[i])), F(throttle[i]), F(brake[i]),
                    F(a_lead[i]), F(mu[i]), P)
        for name, g, w in zip(VehicleState._fields, (x[i] for x in got), want, strict=True):
            assert abs(float(g) - float(w)) <= 1e-9 * max(1.0, abs(float(w))), (name, i, g, w)


# ---------------------------------------------------------------- parameters


@pytest.mark.parametrize("name", [f.name for f in dataclasses.fields(VehicleParams)])
@pytest.mark.parametrize("value", [0, -1])
def test_vehicle_params_must_be_positive(name: str, value: int) -> None:
    """Every parameter must be positive: zero and negative values raise ValueError naming it."""
    with pytest.raises(ValueError, match=name):
        VehicleParams(**{name: F(value)})


def test_vehicle_params_dt_not_above_lag() -> None:
    """dt_s > actuator_lag_s would make the explicit Euler of (5) unstable: ValueError.
    dt_s == actuator_lag_s is allowed (the lag then reaches a_cmd in one step)."""
    with pytest.raises(ValueError, match="dt_s"):
        VehicleParams(dt_s=F("0.3"), actuator_lag_s=F("0.2"))
    p = VehicleParams(dt_s=F("0.2"), actuator_lag_s=F("0.2"))
    # a' = a + 1 * (a_cmd - a) = a_cmd: full brake at 10 m/s, mu 1:
    # -9.81 - 0.02695 - 0.11772 = -9.95467
    assert run(30, 10, 0, 10, 0, 1, 0, 1, params=p).a_host_mps2 == F("-9.95467")


def test_vehicle_params_converted_to_fractions() -> None:
    """Ints, floats and decimal strings become Fractions; the dataclass is frozen;
    to_json round-trips exactly."""
    p = VehicleParams(mass_kg=1200, drag_coefficient="0.25", actuator_lag_s=0.25)  # type: ignore[arg-type]
    assert p.mass_kg == F(1200) and isinstance(p.mass_kg, Fraction)
    assert p.drag_coefficient == F(1, 4)
    assert p.actuator_lag_s == F(1, 4)
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.mass_kg = F(1)  # type: ignore[misc]
    assert VehicleParams(**{k: F(v) for k, v in P.to_json().items()}) == P


@pytest.mark.parametrize("value", ["heavy", math.nan, math.inf])
def test_vehicle_params_non_numeric_or_non_finite(value: object) -> None:
    """A parameter that is not a finite number is a ValueError, like any other bad value
    (callers such as the trace auditor catch ValueError to report bad metadata)."""
    with pytest.raises(ValueError):
        VehicleParams(mass_kg=value)  # type: ignore[arg-type]
