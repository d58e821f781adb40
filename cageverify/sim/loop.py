"""One closed-loop step, written once over the ops interface: cage, dynamics, reward.

``closed_loop`` chains the cage arbitration of :mod:`cageverify.rules` (what
the vehicle applies), the dynamics of :mod:`cageverify.sim.dynamics` and the
reward, so that the simulator's batched kernel, the numpy reference and a z3
encoding all come from this one function.

Reward (after Desjardins and Chaib-draa 2011, as the paper describes it; the
exact shape is our documented choice, PAPER.md gives none):

    r_th    = max(0, 1 - ((TH' - 2) / 1.5)^2)             peaks at 1 at the 2 s target
    r_dir   = 0.1 * clip(s * (TH' - TH) / dt, -1, 1)      s = +1 below the target, -1 above
    r_sc    = -0.1 if the cage intervened (and the penalty is on), else 0
    r       = r_th + r_dir + r_sc

TH' is the headway after the step, capped at ``th_cap_s`` (10 s) so that a
stopped host (TH = +inf) gets a finite, zero headway reward. At the optimum
(TH = 2 s held) r = 1 per step, about 7500 per 5-minute episode.
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction
from typing import Any

from cageverify import rules
from cageverify.ops import Ops
from cageverify.sim.dynamics import VehicleParams, VehicleState, step
from cageverify.sim.lead import LeadParams, governor
from cageverify.spec import CageSpec, Metric


@dataclass(frozen=True)
class RewardParams:
    target_th_s: Fraction = Fraction(2)  # [s] the paper's 2 s time headway
    width_th_s: Fraction = Fraction(3, 2)  # [s] r_th falls to 0 at 2 -/+ 1.5 s
    direction_weight: Fraction = Fraction(1, 10)  # [-] weight of the headway-derivative term
    cage_penalty: Fraction = Fraction(-1, 10)  # [-] r_sc on a step where a cage intervenes
    penalty_on: bool = True
    th_cap_s: Fraction = Fraction(10)  # [s] headway cap for reward and observation


#: the kernel's outputs, in order
OUTPUTS = ("gap_m", "v_host_mps", "a_host_mps2", "v_lead_mps", "a_lead_mps2",
           "th_s", "ttc_s", "throttle", "brake", "intervened", "breach", "fault", "collision", "reward")
#: observation box of v [m/s], v_dot [m/s^2], v_rel = v_host - v_lead [m/s] (TH: [0, th_cap_s])
OBS_BOX = ((0, 80), (-15, 15), (-80, 80))


def closed_loop(ops: Ops[Any, Any], spec: CageSpec, params: VehicleParams, reward: RewardParams,
                gap: Any, v: Any, a: Any, v_lead: Any, action: Any, a_lead_desired: Any, emergency: Any,
                mu: Any, cage_on: Any, lead: LeadParams | None = None) -> dict[str, Any]:
    """One step from the pre-step state; ``cage_on`` > 0.5 applies the cage.

    The lead's desired acceleration goes through its speed governor
    (:func:`cageverify.sim.lead.governor`) unless ``emergency`` > 0.5.

    ``th_s``/``ttc_s``, the cage brakes and the pedals are those of the
    *pre-step* state (what the cage saw when it decided); the state fields are
    the post-step state.
    """
    c = ops.const
    zero, one = c(Fraction(0)), c(Fraction(1))
    ev = rules.evaluate(ops, spec, gap, v, v_lead, action)
    arb = ev.arbitration
    on = ops.lt(c(Fraction(1, 2)), cage_on)
    sat = ops.minimum(ops.maximum(action, ops.neg(one)), one)
    throttle = ops.where(on, arb.throttle, ops.maximum(sat, zero))
    brake = ops.where(on, arb.brake, ops.maximum(ops.neg(sat), zero))
    intervened = ops.and_(on, arb.intervened)

    a_lead = governor(ops, a_lead_desired, emergency, v_lead, params.dt_s, lead or LeadParams())
    nxt = step(ops, VehicleState(gap, v, a, v_lead), throttle, brake, a_lead, mu, params)
    collision = ops.le(nxt.gap_m, zero)

    cap = c(reward.th_cap_s)
    th_now = _capped_th(ops, ev.metrics[Metric.TIME_HEADWAY], cap)
    th_next = _capped_th(ops, rules.metrics(ops, nxt.gap_m, nxt.v_host_mps, nxt.v_lead_mps)[Metric.TIME_HEADWAY], cap)
    r = headway_reward(ops, reward, th_now, th_next, intervened, params.dt_s)

    th = ev.metrics[Metric.TIME_HEADWAY]
    ttc = ev.metrics[Metric.TIME_TO_COLLISION]
    inf = ops.posinf()  # type: ignore[attr-defined]  # float backends only: for the trace
    out = {
        "gap_m": nxt.gap_m, "v_host_mps": nxt.v_host_mps, "a_host_mps2": nxt.a_host_mps2,
        "v_lead_mps": nxt.v_lead_mps,
        # the lead acceleration actually applied: (8) of the dynamics, recovered from the speeds
        "a_lead_mps2": ops.div(ops.sub(nxt.v_lead_mps, v_lead), c(params.dt_s)),
        "th_s": ops.where(th.infinite, inf, th.value), "ttc_s": ops.where(ttc.infinite, inf, ttc.value),
        "throttle": throttle, "brake": brake, "intervened": intervened,
        # the cage would override the policy here (intervened = breach while the cage is on)
        "breach": arb.intervened, "fault": ev.fault,
        "collision": collision, "reward": r,
    }
    for cage in spec.cages:
        out[f"cage:{cage.name}"] = ev.cage_brakes[cage.name]
    return out


def headway_reward(ops: Ops[Any, Any], reward: RewardParams, th_now: Any, th_next: Any, intervened: Any,
                   dt_s: Fraction) -> Any:
    """r = r_th + r_dir + r_sc of the module docstring, from capped headways."""
    c = ops.const
    zero, one = c(Fraction(0)), c(Fraction(1))
    err = ops.div(ops.sub(th_next, c(reward.target_th_s)), c(reward.width_th_s))
    r_th = ops.maximum(zero, ops.sub(one, ops.mul(err, err)))
    rate = ops.div(ops.sub(th_next, th_now), c(dt_s))
    toward = ops.where(ops.lt(th_now, c(reward.target_th_s)), rate, ops.neg(rate))
    r_dir = ops.mul(c(reward.direction_weight), ops.minimum(ops.maximum(toward, ops.neg(one)), one))
    r = ops.add(r_th, r_dir)
    if reward.penalty_on:
        r = ops.add(r, ops.where(intervened, c(reward.cage_penalty), zero))
    return r


def observation(ops: Ops[Any, Any], gap: Any, v: Any, a: Any, v_lead: Any, th_cap_s: Fraction) -> list[Any]:
    """The observation [v, v_dot, v_rel, TH] of a state, clipped to the observation box."""
    th = rules.metrics(ops, gap, v, v_lead)[Metric.TIME_HEADWAY]
    return [clip_obs(ops, v, OBS_BOX[0]), clip_obs(ops, a, OBS_BOX[1]), clip_obs(ops, ops.sub(v, v_lead), OBS_BOX[2]),
            _capped_th(ops, th, ops.const(th_cap_s))]


def clip_obs(ops: Ops[Any, Any], x: Any, box: tuple[int, int]) -> Any:
    return ops.minimum(ops.maximum(x, ops.const(Fraction(box[0]))), ops.const(Fraction(box[1])))


def _capped_th(ops: Ops[Any, Any], th: rules.MetricValue[Any, Any], cap: Any) -> Any:
    return ops.where(th.infinite, cap, ops.minimum(th.value, cap))


def output_names(spec: CageSpec) -> list[str]:
    return [*OUTPUTS, *[f"cage:{c.name}" for c in spec.cages]]
