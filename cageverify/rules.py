"""The cage rules and the arbitration, written once over :class:`~cageverify.ops.Ops`.

Every backend (numpy and torch at run time, z3 in the prover, exact rationals
in replay and tests) evaluates *these* functions, so what is proved and what
runs cannot drift apart. Semantics (PAPER.md, eq. (11)-(13), made explicit):

* TH = gap / v_host [s]; v_host <= 0 gives TH = +inf.
* TTC = gap / closing [s], closing = v_host - v_lead [m/s]; closing <= 0
  (constant or opening gap) gives TTC = +inf.
* gap <= 0 (contact) gives TH = TTC = 0, whatever the speeds.
* A metric of +inf brakes with the cage's ``above`` value, like any metric past
  its last bound.
* A non-finite input (NaN, +-inf) in gap, speeds or action is a *fault*: every
  cage demands full braking (1) and the arbiter applies it.
* Arbitration (eq. (13)): the policy action a in [-1, 1] (positive gas,
  negative brake; outside values saturate to the range) gives the policy brake
  b_pi = max(-a, 0). If some cage demands more than b_pi, or on a fault, the
  applied command is throttle 0 and brake = the largest demand; otherwise the
  policy's action passes through unchanged (bit-exact on the float backends).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from fractions import Fraction
from functools import reduce
from typing import Generic, TypeVar

from cageverify.ops import Ops
from cageverify.spec import Cage, CageSpec, Metric

V = TypeVar("V")
B = TypeVar("B")

ZERO = Fraction(0)
ONE = Fraction(1)


@dataclass(frozen=True)
class MetricValue(Generic[V, B]):
    """A metric that may be +inf. ``value`` is meaningless where ``infinite`` holds."""

    value: V
    infinite: B


@dataclass(frozen=True)
class Arbitration(Generic[V, B]):
    """What the arbiter applies, per sample."""

    demand: V  # largest cage demand, in brake units
    throttle: V  # applied gas pedal in [0, 1]
    brake: V  # applied brake pedal in [0, 1]
    action: V  # the applied command in the policy's convention: throttle - brake
    intervened: B  # the cage overrode the policy (a demand above b_pi, or a fault)


def metrics(ops: Ops[V, B], gap_m: V, v_host_mps: V, v_lead_mps: V) -> dict[Metric, MetricValue[V, B]]:
    """TH and TTC of a state, with the corners of the module docstring.

    Denominators are replaced by 1 where they are not positive, so no backend
    ever divides by zero; the ``infinite`` flag carries those cases instead.
    """
    zero, one = ops.const(ZERO), ops.const(ONE)
    contact = ops.le(gap_m, zero)
    not_contact = ops.not_(contact)

    moving = ops.lt(zero, v_host_mps)
    th = ops.where(contact, zero, ops.div(gap_m, ops.where(moving, v_host_mps, one)))
    th_inf = ops.and_(not_contact, ops.not_(moving))

    closing = ops.sub(v_host_mps, v_lead_mps)
    approaching = ops.lt(zero, closing)
    ttc = ops.where(contact, zero, ops.div(gap_m, ops.where(approaching, closing, one)))
    ttc_inf = ops.and_(not_contact, ops.not_(approaching))

    return {
        Metric.TIME_HEADWAY: MetricValue(th, th_inf),
        Metric.TIME_TO_COLLISION: MetricValue(ttc, ttc_inf),
    }


def segment_brake(ops: Ops[V, B], cage: Cage, metric: MetricValue[V, B], *,
                  closed_right: bool = True) -> V:
    """The cage's piecewise-linear brake at a metric value.

    Segment i covers (upto[i-1], upto[i]] (``closed_right``, the spec's
    semantics). With ``closed_right=False`` each breakpoint is given to the
    segment on its right instead, i.e. the right-hand limit there: the prover
    compares the two to find jumps (``<cage>.continuity``).
    """
    m = metric.value
    brake = ops.const(cage.above)
    for seg in reversed(cage.segments):
        bound = ops.const(seg.upto)
        inside = ops.le(m, bound) if closed_right else ops.lt(m, bound)
        if seg.slope == 0:
            piece = ops.const(seg.intercept)
        else:
            piece = ops.add(ops.mul(ops.const(seg.slope), m), ops.const(seg.intercept))
        brake = ops.where(inside, piece, brake)
    return ops.where(metric.infinite, ops.const(cage.above), brake)


def segment_index(ops: Ops[V, B], cage: Cage, metric: MetricValue[V, B]) -> V:
    """Which segment :func:`segment_brake` uses: i for (upto[i-1], upto[i]], and
    ``len(segments)`` past the last bound or at +inf (the cage's risk level)."""
    one, zero = ops.const(ONE), ops.const(ZERO)
    index = zero
    for seg in cage.segments:
        index = ops.add(index, ops.where(ops.lt(ops.const(seg.upto), metric.value), one, zero))
    return ops.where(metric.infinite, ops.const(Fraction(len(cage.segments))), index)


def cage_brake(ops: Ops[V, B], cage: Cage, metric: MetricValue[V, B], fault: B | None = None) -> V:
    """A cage's demand; full braking on a fault (the cage fails safe)."""
    brake = segment_brake(ops, cage, metric)
    if fault is not None:
        brake = ops.where(fault, ops.const(ONE), brake)
    return brake


def input_fault(ops: Ops[V, B], *inputs: V) -> B:
    """True where any input is NaN or infinite."""
    finite = reduce(ops.and_, (ops.is_finite(x) for x in inputs))
    return ops.not_(finite)


def arbitrate(ops: Ops[V, B], cage_brakes: Sequence[V], action: V, fault: B) -> Arbitration[V, B]:
    """The max-arbitration of eq. (13) between the cages and the policy."""
    if not cage_brakes:
        raise ValueError("arbitration needs at least one cage")
    zero, one = ops.const(ZERO), ops.const(ONE)
    a = ops.minimum(ops.maximum(action, ops.neg(one)), one)  # saturate to [-1, 1]
    # "+ 0" turns a -0.0 into +0.0 (IEEE): max(-0.0, 0.0) may return either zero,
    # and backends differ on which, so pedal values are normalised to +0.0
    b_pi = ops.add(ops.maximum(ops.neg(a), zero), zero)
    demand = reduce(ops.maximum, cage_brakes)
    intervened = ops.or_(fault, ops.lt(b_pi, demand))
    brake = ops.where(intervened, demand, b_pi)
    throttle = ops.where(intervened, zero, ops.add(ops.maximum(a, zero), zero))
    applied = ops.where(intervened, ops.neg(brake), a)
    return Arbitration(demand=demand, throttle=throttle, brake=brake, action=applied,
                       intervened=intervened)


@dataclass(frozen=True)
class Evaluation(Generic[V, B]):
    """Everything the spec computes for a state and a policy action."""

    metrics: Mapping[Metric, MetricValue[V, B]]
    cage_brakes: Mapping[str, V]
    fault: B
    arbitration: Arbitration[V, B]


def evaluate(ops: Ops[V, B], spec: CageSpec, gap_m: V, v_host_mps: V, v_lead_mps: V,
             action: V, fault: B | None = None) -> Evaluation[V, B]:
    """Metrics, every cage's demand and the arbitration of one spec.

    ``fault`` defaults to the non-finite-input mask; the prover passes a free
    boolean instead, since its symbolic reals are always finite.
    """
    if fault is None:
        fault = input_fault(ops, gap_m, v_host_mps, v_lead_mps, action)
    ms = metrics(ops, gap_m, v_host_mps, v_lead_mps)
    brakes = {c.name: cage_brake(ops, c, ms[c.metric], fault) for c in spec.cages}
    arb = arbitrate(ops, list(brakes.values()), action, fault)
    return Evaluation(metrics=ms, cage_brakes=brakes, fault=fault, arbitration=arb)


__all__ = [
    "Arbitration", "Evaluation", "MetricValue", "arbitrate", "cage_brake", "evaluate",
    "input_fault", "metrics", "segment_brake", "segment_index",
]
