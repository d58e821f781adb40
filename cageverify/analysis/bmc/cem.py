"""Falsification by optimisation: the cross-entropy method over the batched simulator.

Where the obvious adversaries and random search find nothing, :func:`cem_falsify`
searches the start state in the box and piecewise-constant sequences of the lead's
acceleration and of the policy's action for the smallest gap, refitting a Gaussian to
the best candidates each round (Rubinstein's cross-entropy method). Its budget is work
(candidates simulated), its randomness a seed, so the same query and seed try the same
candidates on any machine. It may only ever refute: a hit is a
:class:`~cageverify.analysis.bmc.counterexample.Counterexample` for the caller to replay
and certify (:func:`~cageverify.analysis.bmc.counterexample.certify_collision`).
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import numpy as np

from cageverify.analysis.bmc.counterexample import Counterexample, box_state_floats
from cageverify.analysis.bmc.falsifiers import simulator
from cageverify.analysis.query import BmcConfig, InitialBox, LeadBounds, cem_ladder
from cageverify.sim.dynamics import VehicleParams
from cageverify.sim.scenario import Scenario
from cageverify.spec import CageSpec


@dataclass(frozen=True)
class CemBudget:
    """The search's work: ``population`` candidates a round for at most ``rounds``
    rounds; the ``elite`` best refit the sampling distribution; the lead's and the
    policy's sequences are constant over ``segments`` equal stretches of the horizon."""

    population: int = 256
    rounds: int = 8
    elite: int = 24
    segments: int = 6

    def __post_init__(self) -> None:
        if self.population < 16 or self.rounds < 1 or self.segments < 1 or not 1 <= self.elite < self.population:
            raise ValueError(f"not a cross-entropy budget: {self}")

    @property
    def candidates(self) -> int:
        """The most candidates the search simulates."""
        return self.population * self.rounds


def cem_budgets(cfg: BmcConfig) -> list[CemBudget]:
    """The searches a query's configuration runs, in order (:func:`~cageverify.analysis.query.cem_ladder`;
    each elite 3/32 of a round)."""
    return [CemBudget(population=pop, rounds=rounds, elite=max(2, pop * 3 // 32), segments=seg)
            for pop, rounds, seg in cem_ladder(cfg)]


@dataclass(frozen=True)
class Candidate:
    """One point of the search space: the start as u in [0, 1]^4 over the box (speed,
    closing speed, gap or headway, acceleration) and one action and one lead acceleration
    per step."""

    u: tuple[float, float, float, float]
    actions: tuple[float, ...]
    lead_accels_mps2: tuple[float, ...]


@dataclass(frozen=True)
class CemOutcome:
    """What the search found: a counterexample (or None), the candidates it simulated,
    and the smallest time to collision it reached [s] (gap over closing speed; -inf when
    it found a collision)."""

    counterexample: Counterexample | None
    candidates: int
    min_ttc_s: float
    rounds: int
    #: the last round's best candidates, best first, for a descent to start from (empty on a hit)
    elite: tuple[Candidate, ...] = ()


#: the closing speed below which a time to collision is taken at this speed [m/s]
_CLOSING_FLOOR_MPS = 1e-3


def _starts(box: InitialBox, u: np.ndarray) -> list[tuple[float, float, float, float]]:
    """Start states of the box for points u in [0, 1]^4 (speed, closing, gap or headway,
    acceleration), as floats inside the box."""
    gap_pair = box.gap_m if box.gap_m is not None else box.time_headway_s
    assert gap_pair is not None
    out = []
    for uv, uc, ug, ua in u:
        v = box.v_host_mps[0] + Fraction(float(uv)) * (box.v_host_mps[1] - box.v_host_mps[0])
        cl = box.closing_mps[0] + Fraction(float(uc)) * (box.closing_mps[1] - box.closing_mps[0])
        g = gap_pair[0] + Fraction(float(ug)) * (gap_pair[1] - gap_pair[0])
        a = box.a_host_mps2[0] + Fraction(float(ua)) * (box.a_host_mps2[1] - box.a_host_mps2[0])
        gap = g if box.gap_m is not None else g * v
        out.append(box_state_floats(box, gap, v, max(v - cl, Fraction(0)), a))
    return out


def simulate(env: Any, starts: list[tuple[float, float, float, float]], friction: float, lead: np.ndarray,
              act: np.ndarray, dt: float, policy: Any = None) -> tuple[np.ndarray, np.ndarray]:
    """Run every candidate to the horizon: its smallest time to collision and its collision
    step (-1: none). With ``policy`` (observations -> actions) the policy drives, and
    ``act`` receives the actions it took."""
    n = lead.shape[1]
    scns = [Scenario(name="cem", description="", duration_s=float(n * dt), friction=friction, gap_m=g,
                     v_host_mps=v, v_lead_mps=vl, a_host_mps2=a, profile="acceleration", times_s=(0.0,),
                     values=(0.0,)) for g, v, vl, a in starts]
    env.reset(None, scenarios=scns)
    if policy is not None:
        policy.reset()
    ttc = np.full(len(starts), np.inf)
    hit = np.full(len(starts), -1)
    for t in range(n):
        running = ~env.done
        if policy is not None:
            act[:, t] = np.clip(policy(env.observe()), -1.0, 1.0)
        _obs, _r, term, _tr, _info = env.step(act[:, t], lead_accel=lead[:, t])
        # the time to collision at the current speeds: what the search drives down (the plain
        # gap is smallest at the start for most candidates and so guides nothing)
        now = env.gap / np.maximum(env.v - env.v_lead, _CLOSING_FLOOR_MPS)
        ttc = np.minimum(ttc, np.where(running, now, np.inf))
        hit = np.where((hit < 0) & term, t + 1, hit)
        if env.done.all():
            break
    return np.where(hit > 0, -np.inf, ttc), hit


def candidates_from(u: np.ndarray, actions: np.ndarray, lead: np.ndarray) -> list[Candidate]:
    """Candidates from arrays: u (N x 4), per-step actions and lead accelerations (N x n)."""
    return [Candidate(tuple(float(z) for z in u[i]), tuple(float(z) for z in actions[i]),  # type: ignore[arg-type]
                      tuple(float(z) for z in lead[i])) for i in range(len(u))]


def cem_falsify(spec: CageSpec, box: InitialBox, friction: Fraction, *, lead: LeadBounds | None = None,
                params: VehicleParams | None = None, horizon_steps: int = 250, budget: CemBudget | None = None,
                seed: int = 0, policy: Any = None, cage: bool = True) -> CemOutcome:
    """Search the box and both adversaries' sequences for a collision within the horizon
    by the cross-entropy method (module doc). The first round with a collision ends the
    search and its earliest collision is returned. With ``policy`` (a batched policy:
    observations -> actions, with ``reset``) the policy drives instead of the adversary
    and only the start state and the lead are searched; the counterexample records the
    actions it took. ``cage=False`` searches the loop without the cage."""
    b = budget or CemBudget()
    lb = lead or LeadBounds()
    p = params or VehicleParams()
    dt = float(p.dt_s)
    n, k, m = horizon_steps, b.segments, b.population
    a_min, a_max = float(lb.a_min_mps2), float(lb.a_max_mps2)
    lo = np.concatenate([np.zeros(4), np.full(k, a_min), np.full(k, -1.0)])
    hi = np.concatenate([np.ones(4), np.full(k, a_max), np.full(k, 1.0)])
    # start: the box's middle, the lead anywhere, the policy leaning on the throttle
    mean = np.concatenate([np.full(4, 0.5), np.full(k, (a_min + a_max) / 2), np.full(k, 1.0)])
    std = np.concatenate([np.full(4, 0.5), np.full(k, (a_max - a_min) / 2), np.full(k, 1.0)])
    rng = np.random.default_rng(seed)
    env = simulator(spec, p, m, cage=cage)
    stretch = np.minimum(np.arange(n) * k // max(n, 1), k - 1)  # the segment of each step
    best = np.inf
    for r in range(b.rounds):
        x = np.clip(mean + std * rng.standard_normal((m, len(mean))), lo, hi)
        if r == 0:  # the box's 16 corners, the lead braking throughout, the policy at full throttle
            corners = np.array([[(j >> d) & 1 for d in range(4)] for j in range(16)], dtype=float)
            x[:16] = np.concatenate([corners, np.full((16, k), a_min), np.ones((16, k))], axis=1)
        starts = _starts(box, x[:, :4])
        lead_seq = x[:, 4:4 + k][:, stretch]
        act_seq = x[:, 4 + k:][:, stretch].copy()
        gaps, hit = simulate(env, starts, float(friction), lead_seq, act_seq, dt, policy)
        best = min(best, float(gaps.min()))
        found = [(int(hit[i]), i) for i in range(m) if hit[i] > 0]
        if found:
            steps, i = min(found)
            g, v, vl, a = starts[i]
            cex = Counterexample(g, v, vl, a, float(friction), tuple(float(z) for z in act_seq[i, :steps]),
                                 tuple(float(z) for z in lead_seq[i, :steps]),
                                 f"cross-entropy search (seed {seed}, round {r + 1}, candidate {i}"
                                 + (", the policy driving" if policy is not None else "") + ")", dt)
            return CemOutcome(cex, (r + 1) * m, best, r + 1)
        ranked = np.argsort(gaps, kind="stable")[:b.elite]
        elite = x[ranked]
        last = candidates_from(x[ranked, :4], act_seq[ranked], lead_seq[ranked])
        mean = elite.mean(axis=0)
        std = np.maximum(elite.std(axis=0), 1e-3 * (hi - lo))  # never collapse to a point
    return CemOutcome(None, b.rounds * m, best, b.rounds, tuple(last))


def cem_search(spec: CageSpec, box: InitialBox, friction: Fraction, cfg: BmcConfig, *, seed: int,
               lead: LeadBounds | None = None, params: VehicleParams | None = None, policy: Any = None,
               cage: bool = True) -> CemOutcome:
    """The query's cross-entropy searches (:func:`cem_budgets`), each with the query's seed,
    until one collides: their candidates summed, the last one's elite."""
    spent, rounds, best = 0, 0, float("inf")
    out = CemOutcome(None, 0, best, 0)
    for b in cem_budgets(cfg):
        out = cem_falsify(spec, box, friction, lead=lead, params=params, horizon_steps=cfg.horizon_steps, budget=b,
                          seed=seed, policy=policy, cage=cage)
        spent, rounds, best = spent + out.candidates, rounds + out.rounds, min(best, out.min_ttc_s)
        if out.counterexample is not None:
            break
    return CemOutcome(out.counterexample, spent, best, rounds, out.elite)


__all__ = ["Candidate", "CemBudget", "CemOutcome", "candidates_from", "cem_budgets", "cem_falsify", "cem_search",
           "simulate"]
