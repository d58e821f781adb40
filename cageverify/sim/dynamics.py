"""Longitudinal vehicle-following dynamics: one pure step over the ops interface.

The paper simulated the host with a neural model of IPG CarMaker; neither is
available, so this is the project's own documented point-mass model. It is
written once over :class:`~cageverify.ops.Ops`, like the cage rules, so the
simulator runs it batched (numpy, torch, or the compiled kernel) and the
closed-loop prover can encode it in z3 unchanged.

VehicleState (all SI units):

==============  ======  ===============================================
``gap_m``       m       bumper-to-bumper distance to the lead vehicle
``v_host_mps``  m/s     host speed (never negative: no reversing)
``a_host_mps2`` m/s^2   host acceleration (first-order actuator output)
``v_lead_mps``  m/s     lead speed (never negative)
==============  ======  ===============================================

Inputs per step: the applied pedals (``throttle``, ``brake`` in [0, 1], i.e.
after the cage), the lead's acceleration [m/s^2] and the road friction mu.

One step of ``dt_s`` (equation numbers refer to this docstring):

(1) drive   a_drive = throttle * min(F_max / m, P_max / (m * max(v, v_P)), mu * g)
(2) brake   a_brake = brake * mu * g                (brake 1 = the friction limit)
(3) resist  a_res   = k_aero * v^2 + c_rr * g * [v > 0]
(4) command a_cmd   = a_drive - a_brake - a_res
(5) lag     a'      = a + (dt / tau) * (a_cmd - a)  (explicit Euler of tau a_dot = a_cmd - a)
(6) stop    a'      = max(a', -v / dt)              (brakes hold a stopped car; no reversing)
(7) host    v'      = max(v + a' dt, 0)
(8) lead    v_l'    = max(v_l + max(a_l, -mu g) dt, 0)   (the lead, too, cannot out-brake friction)
(9) gap     gap'    = gap + dt * ((v_l + v_l') - (v + v')) / 2   (trapezoid on both speeds)
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from fractions import Fraction
from typing import Generic, NamedTuple, TypeVar

from cageverify.ops import Ops

V = TypeVar("V")
B = TypeVar("B")


@dataclass(frozen=True)
class VehicleParams:
    """Host vehicle and sampling parameters. Defaults: a mid-size passenger car.

    Values are exact rationals so that the z3 encoding uses the same numbers.
    """

    mass_kg: Fraction = Fraction(1500)  # [kg] mid-size sedan, kerb + driver (CarMaker demo car ~1.5 t)
    drag_coefficient: Fraction = Fraction("0.30")  # [-] Cd of a modern sedan (0.25-0.35)
    frontal_area_m2: Fraction = Fraction("2.2")  # [m^2] typical passenger car
    air_density_kgpm3: Fraction = Fraction("1.225")  # [kg/m^3] ISA sea level, 15 degC
    rolling_resistance: Fraction = Fraction("0.012")  # [-] car tyre on asphalt (0.010-0.015)
    max_tractive_force_n: Fraction = Fraction(6000)  # [N] low-gear wheel force limit (4 m/s^2 at 1.5 t)
    max_power_w: Fraction = Fraction(110000)  # [W] 110 kW engine at the wheels
    power_floor_speed_mps: Fraction = Fraction(1)  # [m/s] v_P in (1): avoids P/v blowing up at rest
    actuator_lag_s: Fraction = Fraction("0.2")  # [s] tau, first-order powertrain/brake lag
    gravity_mps2: Fraction = Fraction("9.81")  # [m/s^2] g
    dt_s: Fraction = Fraction(1, 25)  # [s] 25 Hz, the paper's sampling period (40 ms)

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, Fraction):
                try:
                    object.__setattr__(self, f.name, Fraction(v))
                except (TypeError, ValueError, OverflowError):
                    raise ValueError(f"vehicle parameter {f.name} must be a finite number, got {v!r}") from None
        for f in fields(self):
            if getattr(self, f.name) <= 0:
                raise ValueError(f"vehicle parameter {f.name} must be positive")
        if self.dt_s > self.actuator_lag_s:
            raise ValueError("dt_s must not exceed actuator_lag_s (explicit Euler of the lag is unstable)")

    @property
    def aero_coefficient_per_m(self) -> Fraction:
        """k_aero in (3): 0.5 rho Cd A / m [1/m]."""
        return Fraction(1, 2) * self.air_density_kgpm3 * self.drag_coefficient * self.frontal_area_m2 / self.mass_kg

    def to_json(self) -> dict[str, str]:
        return {k: str(v) for k, v in asdict(self).items()}


class VehicleState(NamedTuple, Generic[V]):
    gap_m: V
    v_host_mps: V
    a_host_mps2: V
    v_lead_mps: V


def step(ops: Ops[V, B], state: VehicleState[V], throttle: V, brake: V, a_lead_mps2: V, mu: V,
         params: VehicleParams) -> VehicleState[V]:
    """One sampling period of the module docstring's equations (1)-(9)."""
    c = ops.const
    gap, v, a, v_lead = state
    zero = c(Fraction(0))
    dt = c(params.dt_s)
    g = c(params.gravity_mps2)
    mu_g = ops.mul(mu, g)

    # (1) tractive limit: force, power (guarded at low speed), friction
    v_floor = ops.maximum(v, c(params.power_floor_speed_mps))
    a_power = ops.div(c(params.max_power_w / params.mass_kg), v_floor)
    a_drive_max = ops.minimum(ops.minimum(c(params.max_tractive_force_n / params.mass_kg), a_power), mu_g)
    a_drive = ops.mul(throttle, a_drive_max)
    # (2) braking is limited by road friction
    a_brake = ops.mul(brake, mu_g)
    # (3) aerodynamic drag and rolling resistance (rolling only while moving)
    moving = ops.lt(zero, v)
    a_res = ops.add(ops.mul(c(params.aero_coefficient_per_m), ops.mul(v, v)),
                    ops.where(moving, c(params.rolling_resistance * params.gravity_mps2), zero))
    # (4)-(5) commanded acceleration through the first-order actuator lag
    a_cmd = ops.sub(ops.sub(a_drive, a_brake), a_res)
    a_next = ops.add(a, ops.mul(c(params.dt_s / params.actuator_lag_s), ops.sub(a_cmd, a)))
    # (6) a stopped car is held, not reversed
    a_next = ops.maximum(a_next, ops.neg(ops.div(v, dt)))
    # (7) host speed
    v_next = ops.maximum(ops.add(v, ops.mul(a_next, dt)), zero)
    # (8) lead speed, its deceleration limited by the same friction
    a_l = ops.maximum(a_lead_mps2, ops.neg(mu_g))
    v_lead_next = ops.maximum(ops.add(v_lead, ops.mul(a_l, dt)), zero)
    # (9) gap, trapezoidal in both speeds
    half_dt = c(params.dt_s / 2)
    closing_sum = ops.sub(ops.add(v_lead, v_lead_next), ops.add(v, v_next))
    gap_next = ops.add(gap, ops.mul(half_dt, closing_sum))
    return VehicleState(gap_next, v_next, a_next, v_lead_next)


def collided(ops: Ops[V, B], state: VehicleState[V]) -> B:
    """Contact: the gap closed (gap <= 0)."""
    return ops.le(state.gap_m, ops.const(Fraction(0)))


__all__ = ["VehicleParams", "VehicleState", "collided", "step"]
