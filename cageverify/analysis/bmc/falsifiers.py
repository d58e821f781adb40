"""Falsifiers: adversaries tried in the batched simulator, which may only ever refute.

:func:`falsify` tries the obvious ones from the box's riskiest corner (full throttle,
the lead holding then braking); :func:`search_falsify` random ones, seeded by the
query. A hit is a :class:`~cageverify.analysis.bmc.counterexample.Counterexample`
for the caller to replay.
"""

from __future__ import annotations

from fractions import Fraction
from typing import Any

import numpy as np

from cageverify.analysis.bmc.counterexample import Counterexample, box_state_floats
from cageverify.analysis.query import InitialBox, LeadBounds
from cageverify.analysis.step_graph import vehicle_key
from cageverify.errors import InternalError
from cageverify.sim.dynamics import VehicleParams
from cageverify.sim.scenario import Scenario
from cageverify.spec import CageSpec

#: simulators of the falsifiers, keyed by the cages' content (not the file's hash), the
#: vehicle parameters and the batch width
_SIMULATORS: dict[tuple[str, str, int, bool], Any] = {}
SIMULATOR_CACHE_MAX = 64  # the most simulators kept (the oldest goes first)


def clear_simulator_cache() -> None:
    """Forget every memoised simulator (tests compare against a cold start)."""
    _SIMULATORS.clear()


def simulator(spec: CageSpec, params: VehicleParams, n: int, *, cage: bool = True) -> Any:
    """The batched simulator of ``n`` lanes for a spec and vehicle (the cage on, or off),
    memoised by their content."""
    from cageverify.sim.vector import SimConfig, VectorFollowing

    key = (spec.content_digest, vehicle_key(params), n, bool(cage))
    env = _SIMULATORS.get(key)
    if env is None:
        while len(_SIMULATORS) >= SIMULATOR_CACHE_MAX:
            del _SIMULATORS[next(iter(_SIMULATORS))]
        env = VectorFollowing(n, spec, cage_enabled=cage, config=SimConfig(vehicle=params))
        _SIMULATORS[key] = env
    return env


def _risky_corner(box: InitialBox) -> tuple[Fraction, Fraction, Fraction, Fraction]:
    """Fastest host, smallest gap, slowest lead, largest host acceleration."""
    v = box.v_host_mps[1]
    vl = max(v - box.closing_mps[1], Fraction(0))
    gap = box.gap_m[0] if box.gap_m is not None else box.time_headway_s[0] * v  # type: ignore[index]
    return gap, v, vl, box.a_host_mps2[1]


def falsify(spec: CageSpec, box: InitialBox, friction: Fraction, *, lead: LeadBounds | None = None,
            params: VehicleParams | None = None, horizon_steps: int = 250) -> Counterexample | None:
    """Try the obvious adversaries from the box's riskiest corner in the simulator:
    the policy at full throttle throughout, the lead holding 0 or a_max for j steps
    and then braking at a_min. The first that collides (fewest steps) is returned."""
    lb = lead or LeadBounds()
    p = params or VehicleParams()
    dt = float(p.dt_s)
    n = horizon_steps
    starts = sorted({0, 5, 12, 25, 50, 75, 100, 150, 200} & set(range(n)))
    holds = [Fraction(0)] + ([lb.a_max_mps2] if lb.a_max_mps2 > 0 else [])
    holds = [h for h in holds if lb.a_min_mps2 <= h <= lb.a_max_mps2] or [lb.a_max_mps2]
    plans = [(h, j) for h in holds for j in starts]
    width = 32
    if len(plans) > width:
        raise InternalError("too many falsifier plans")
    env = simulator(spec, p, width)
    gap, v, vl, a = box_state_floats(box, *_risky_corner(box))
    scn = Scenario(name="falsify", description="", duration_s=float(n * dt), friction=float(friction),
                   gap_m=gap, v_host_mps=v, v_lead_mps=vl, a_host_mps2=a, profile="acceleration",
                   times_s=(0.0,), values=(0.0,))
    env.reset(None, scenarios=[scn] * width)
    lead_seq = np.full((width, n), float(lb.a_min_mps2))
    for r, (h, j) in enumerate(plans):
        lead_seq[r, :j] = float(h)
    hit = np.full(width, -1)
    actions = np.ones(width)
    for t in range(n):
        _obs, _r, term, _tr, _info = env.step(actions, lead_accel=lead_seq[:, t])
        hit = np.where((hit < 0) & term, t + 1, hit)
        if (hit[:len(plans)] > 0).any():
            break
        if env.done[:len(plans)].all():
            break
    found = [(int(hit[r]), r) for r in range(len(plans)) if hit[r] > 0]
    if not found:
        return None
    steps, r = min(found)
    h, j = plans[r]
    return Counterexample(gap, v, vl, a, float(friction), tuple([1.0] * steps),
                          tuple(float(x) for x in lead_seq[r, :steps]),
                          f"falsifier: full throttle; lead holds {h} m/s^2 for {j} steps, then {lb.a_min_mps2} m/s^2",
                          dt)


def search_falsify(spec: CageSpec, box: InitialBox, friction: Fraction, *, lead: LeadBounds | None = None,
                   params: VehicleParams | None = None, horizon_steps: int = 250, candidates: int = 1024,
                   seed: int = 0) -> Counterexample | None:
    """Random adversaries in the batched simulator, where the obvious ones found nothing:
    initial states drawn from the box (half of them at its corners), lead accelerations
    piecewise constant over random stretches of 3-60 steps (a_min, 0, a_max or uniform
    in between), the policy at full throttle or, for a third of the candidates,
    piecewise constant too. Seeded: the same query and seed try the same candidates.
    Returns the earliest collision of the first batch that has one, or None."""
    lb = lead or LeadBounds()
    p = params or VehicleParams()
    n = horizon_steps
    dt = float(p.dt_s)
    rng = np.random.default_rng(seed)
    width = 512
    env = simulator(spec, p, width)
    a_min, a_max = float(lb.a_min_mps2), float(lb.a_max_mps2)
    gap_pair = box.gap_m if box.gap_m is not None else box.time_headway_s
    assert gap_pair is not None
    for start in range(0, candidates, width):
        m = min(width, candidates - start)
        states = []
        for r in range(width):
            corner = r % 2 == 0
            pick = (lambda lo_hi: lo_hi[int(rng.integers(2))]) if corner else \
                (lambda lo_hi: Fraction(float(rng.uniform(float(lo_hi[0]), float(lo_hi[1])))))
            v = pick(box.v_host_mps)
            cl = pick(box.closing_mps)
            gp = pick(gap_pair)
            a = pick(box.a_host_mps2)
            gap = gp if box.gap_m is not None else gp * v
            states.append(box_state_floats(box, gap, v, max(v - cl, Fraction(0)), a))
        scns = [Scenario(name="search", description="", duration_s=float(n * dt), friction=float(friction),
                         gap_m=g, v_host_mps=v, v_lead_mps=vl, a_host_mps2=a, profile="acceleration",
                         times_s=(0.0,), values=(0.0,)) for g, v, vl, a in states]
        env.reset(None, scenarios=scns)
        lead_seq = np.empty((width, n))
        act_seq = np.ones((width, n))
        for r in range(width):
            t = 0
            while t < n:
                k = int(rng.integers(3, 61))
                choice = int(rng.integers(4))
                lead_seq[r, t:t + k] = (a_min, 0.0 if a_min <= 0 <= a_max else a_max, a_max,
                                        float(rng.uniform(a_min, a_max)))[choice]
                t += k
            if r % 3 == 2:
                t = 0
                while t < n:
                    k = int(rng.integers(3, 61))
                    act_seq[r, t:t + k] = (1.0, 0.0, float(rng.uniform(-1, 1)))[int(rng.integers(3))]
                    t += k
        hit = np.full(width, -1)
        for t in range(n):
            _obs, _r, term, _tr, _info = env.step(act_seq[:, t], lead_accel=lead_seq[:, t])
            hit = np.where((hit < 0) & term, t + 1, hit)
            if env.done[:m].all():
                break
        found = [(int(hit[r]), r) for r in range(m) if hit[r] > 0]
        if found:
            steps, r = min(found)
            g, v, vl, a = states[r]
            return Counterexample(g, v, vl, a, float(friction), tuple(float(x) for x in act_seq[r, :steps]),
                                  tuple(float(x) for x in lead_seq[r, :steps]),
                                  f"random search (seed {seed}, candidate {start + r} of {candidates})", dt)
    return None
