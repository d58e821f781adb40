"""Falsification by gradient descent through the closed-loop step, on the torch backend of ops.

Where the cross-entropy search (:mod:`cageverify.analysis.bmc.cem`) comes close but
finds no collision, :func:`gradient_falsify` takes its best candidates and descends the
smallest gap over the horizon by projected Adam steps. The rollout is
:func:`~cageverify.sim.loop.closed_loop` itself, evaluated by
:class:`~cageverify.ops.TorchOps` in float64, so the gradient is that of the simulator's
own step (differentiable almost everywhere: the cage's branches, the friction caps and
the v = 0 clamps are piecewise). Every step's action and lead acceleration is free (not
piecewise constant), within [-1, 1] and the lead's bounds; the start state moves within
the box. The budget is work (descent steps over a fixed number of candidates), the
randomness none: the same candidates give the same descent on any machine. It may only
ever refute: a hit is a :class:`~cageverify.analysis.bmc.counterexample.Counterexample`
that the caller replays in the float64 simulator and certifies exactly.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from fractions import Fraction
from typing import Any

import numpy as np

from cageverify.analysis.bmc.cem import Candidate, simulate
from cageverify.analysis.bmc.counterexample import Counterexample, box_state_floats
from cageverify.analysis.bmc.falsifiers import simulator
from cageverify.analysis.query import InitialBox, LeadBounds
from cageverify.sim.dynamics import VehicleParams
from cageverify.sim.lead import LeadParams
from cageverify.sim.loop import RewardParams, closed_loop
from cageverify.spec import CageSpec


@dataclass(frozen=True)
class GradientBudget:
    """``starts`` candidates descended together for at most ``steps`` Adam steps of rate
    ``lr`` (a fraction of each variable's range per step)."""

    starts: int = 16
    steps: int = 30
    lr: float = 0.02

    def __post_init__(self) -> None:
        if not (1 <= self.starts <= 4096 and 1 <= self.steps <= 100_000 and 0 < self.lr <= 1):
            raise ValueError(f"not a gradient budget: {self}")

    @property
    def rollouts(self) -> int:
        """The most rollouts (each forward and backward over the horizon) the search runs."""
        return self.starts * self.steps


@dataclass(frozen=True)
class GradientOutcome:
    """What the descent found: a counterexample (or None), the descent steps it took, the
    rollouts it ran and the smallest gap it reached [m] (<= 0 when it found a collision)."""

    counterexample: Counterexample | None
    steps: int
    rollouts: int
    min_gap_m: float


def start_state(torch: Any, box: InitialBox, u: Any) -> tuple[Any, Any, Any, Any]:
    """The start states (gap, v, a, v_lead) of the box at u in [0, 1]^(N x 4), as tensors
    differentiable in u (the same map as the cross-entropy search's)."""
    def lerp(pair: tuple[Fraction, Fraction], w: Any) -> Any:
        return float(pair[0]) + w * float(pair[1] - pair[0])

    v = lerp(box.v_host_mps, u[:, 0])
    closing = lerp(box.closing_mps, u[:, 1])
    if box.gap_m is not None:
        gap = lerp(box.gap_m, u[:, 2])
    else:
        assert box.time_headway_s is not None
        gap = lerp(box.time_headway_s, u[:, 2]) * v
    a = lerp(box.a_host_mps2, u[:, 3])
    return gap, v, a, torch.clamp(v - closing, min=0.0)


def _rollout(torch: Any, ops: Any, spec: CageSpec, p: VehicleParams, box: InitialBox, friction: float,
             u: Any, act: Any, lead: Any, cage: bool) -> tuple[Any, Any]:
    """Every candidate to the horizon: the gaps after each step (N x n) and the first
    collision step (N,; 0: none)."""
    gap, v, a, vl = start_state(torch, box, u)
    n_cand, n = act.shape
    one = torch.ones(n_cand, dtype=torch.float64)
    mu, cage_on = friction * one, (1.0 if cage else 0.0) * one
    reward, lead_params = RewardParams(), LeadParams()
    gaps = []
    for t in range(n):
        out = closed_loop(ops, spec, p, reward, gap, v, a, vl, act[:, t], lead[:, t], one, mu, cage_on,
                          lead=lead_params)
        gap, v, a, vl = out["gap_m"], out["v_host_mps"], out["a_host_mps2"], out["v_lead_mps"]
        gaps.append(gap)
    g = torch.stack(gaps, dim=1)
    hit = g <= 0
    first = torch.where(hit.any(dim=1), hit.to(torch.int64).argmax(dim=1) + 1, torch.zeros(n_cand, dtype=torch.int64))
    return g, first


def gradient_falsify(spec: CageSpec, box: InitialBox, friction: Fraction, starts: Sequence[Candidate], *,
                     lead: LeadBounds | None = None, params: VehicleParams | None = None,
                     budget: GradientBudget | None = None, cage: bool = True,
                     label: str = "gradient descent") -> GradientOutcome:
    """Descend the smallest gap over the horizon from ``starts`` (at most
    ``budget.starts`` of them, in order) by projected Adam (module doc). The first step
    with a collision ends the search; its earliest collision is returned."""
    import torch

    b = budget or GradientBudget()
    lb = lead or LeadBounds()
    p = params or VehicleParams()
    cand = list(starts)[:b.starts]
    if not cand:
        return GradientOutcome(None, 0, 0, float("inf"))
    n = len(cand[0].actions)
    if any(len(c.actions) != n or len(c.lead_accels_mps2) != n for c in cand) or n < 1:
        raise ValueError("every start needs one action and one lead acceleration per step of one horizon")
    from cageverify.ops import TorchOps

    ops = TorchOps(dtype=torch.float64)
    a_min, a_max = float(lb.a_min_mps2), float(lb.a_max_mps2)
    f64 = torch.float64
    lo = torch.cat([torch.zeros(4, dtype=f64), torch.full((n,), -1.0, dtype=f64), torch.full((n,), a_min, dtype=f64)])
    hi = torch.cat([torch.ones(4, dtype=f64), torch.full((n,), 1.0, dtype=f64), torch.full((n,), a_max, dtype=f64)])
    width = torch.clamp(hi - lo, min=1e-12)  # steps are taken in units of each variable's range
    x = torch.tensor([[*c.u, *c.actions, *c.lead_accels_mps2] for c in cand], dtype=f64)
    x = torch.minimum(torch.maximum(x, lo), hi)
    alpha = torch.full((len(x),), b.lr, dtype=f64)
    rollouts = 0

    def evaluate(z: Any, grad: bool) -> tuple[Any, Any]:
        nonlocal rollouts
        rollouts += len(z)
        g, first = _rollout(torch, ops, spec, p, box, float(friction), z[:, :4], z[:, 4:4 + n], z[:, 4 + n:], cage)
        return g.min(dim=1).values, first

    env = simulator(spec, p, 1, cage=cage)
    dt = float(p.dt_s)

    def hit(z: Any, first: Any, k: int) -> GradientOutcome | None:
        """The earliest collision of the float64 simulator among the candidates that collide
        here (the two backends may differ in the last bits, so only the simulator's count)."""
        for i in sorted((j for j in range(len(z)) if first[j] > 0), key=lambda j: (int(first[j]), j)):
            zi = z[i].detach()
            cex = _counterexample(box, friction, zi[:4], zi[4:4 + n], zi[4 + n:], n, p,
                                  f"{label} (step {k}, candidate {i})")
            _ttc, at = simulate(env, [(cex.gap_m, cex.v_host_mps, cex.v_lead_mps, cex.a_host_mps2)], float(friction),
                                np.array([cex.lead_accels_mps2]), np.array([cex.actions]), dt)
            if at[0] > 0:
                steps = int(at[0])
                return GradientOutcome(replace(cex, actions=cex.actions[:steps],
                                               lead_accels_mps2=cex.lead_accels_mps2[:steps]), k, rollouts,
                                       float(low.min()))
        return None

    with torch.no_grad():
        low, first = evaluate(x, False)
    best = float(low.min())
    got = hit(x, first, 0)
    if got is not None:
        return got
    for k in range(1, b.steps + 1):
        z = x.clone().requires_grad_(True)
        val, _ = evaluate(z, True)
        val.sum().backward()  # each candidate's smallest gap, descended independently
        assert z.grad is not None
        d = z.grad * width  # the gradient in range units, then a step of alpha ranges along it
        norm = torch.linalg.vector_norm(d, dim=1, keepdim=True)
        step = torch.where(norm > 0, d / torch.clamp(norm, min=1e-300), torch.zeros_like(d))
        with torch.no_grad():
            trial = torch.minimum(torch.maximum(x - alpha[:, None] * step * width, lo), hi)
            t_low, t_first = evaluate(trial, False)
            better = t_low < low  # a backtracking line search: a step that does not help is halved
            x = torch.where(better[:, None], trial, x)
            low = torch.where(better, t_low, low)
            alpha = torch.where(better, alpha * 1.5, alpha / 2)
            best = min(best, float(low.min()))
            got = hit(trial, t_first, k)
            if got is not None:
                return got
    return GradientOutcome(None, b.steps, rollouts, best)


def _counterexample(box: InitialBox, friction: Fraction, u: Any, act: Any, ld: Any, steps: int,
                    p: VehicleParams, source: str) -> Counterexample:
    """The candidate as floats for the simulator, its start nudged into the box."""
    import torch

    with torch.no_grad():
        gap, v, a, vl = start_state(torch, box, u.detach().reshape(1, 4))
    g, vv, vlf, af = box_state_floats(box, Fraction(float(gap[0])), Fraction(float(v[0])), Fraction(float(vl[0])),
                                      Fraction(float(a[0])))
    return Counterexample(g, vv, vlf, af, float(friction), tuple(float(x) for x in act.detach()[:steps]),
                          tuple(float(x) for x in ld.detach()[:steps]), source, float(p.dt_s))


__all__ = ["GradientBudget", "GradientOutcome", "gradient_falsify", "start_state"]
