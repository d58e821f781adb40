"""Box paving of the caged closed loop (cageverify.analysis.paving): soundness first.

The vectorised enclosures are checked against the exact rational step on
random boxes (every sampled exact successor must lie inside), then the
precision the proofs rely on is checked on states worked out by hand, then
the proofs themselves: the full-braking toy cage to the horizon where both
vehicles have stopped, and over 10 s at 25 Hz in under 10 s; a paving never
proves a query that has a counterexample.
"""

from __future__ import annotations

import random
from fractions import Fraction

import numpy as np
import pytest

from cageverify import spec as specmod
from cageverify.analysis import bmc, paving
from cageverify.analysis.bmc import STATE, BmcConfig, InitialBox, LeadBounds, TransitionSystem
from cageverify.prover.engine import ProofVerdict
from cageverify.sim.dynamics import VehicleParams
from tests.test_bmc import exact_step

P = VehicleParams()
MU = Fraction(4, 5)
FULL_BOX = InitialBox(v_host_mps=(Fraction(20), Fraction(25)), time_headway_s=(Fraction(3, 2), Fraction(2)),
                      closing_mps=(Fraction(0), Fraction(2)))


def _enclose(spec: specmod.CageSpec, mu: Fraction, lo: list[float], hi: list[float],
             case_depth: int = 0) -> dict[str, tuple[float, float]]:
    g = bmc.trace_step(spec, mu, P)
    vals = paving.batch_graph(g).evaluate([(np.array([a]), np.array([b])) for a, b in zip(lo, hi, strict=True)],
                                          case_depth)
    return {s: (float(vals[g.outputs[s]][0][0]), float(vals[g.outputs[s]][1][0])) for s in STATE}


@pytest.mark.parametrize("case_depth", [0, 1])
@pytest.mark.parametrize("which", ["toy", "bundled"])
@pytest.mark.parametrize("mu", [Fraction(2, 5), Fraction(4, 5), Fraction(1)])
def test_every_exact_successor_lies_in_the_enclosure(which: str, mu: Fraction, case_depth: int,
                                                     full_brake: specmod.CageSpec, bundled: specmod.CageSpec) -> None:
    """200 random boxes (points, thin and wide; at rest, crawling and fast; the action
    free or fixed), 12 exact successors each, corners included: all inside."""
    spec = full_brake if which == "toy" else bundled
    rnd = random.Random(f"{which}{mu}{case_depth}")
    g = bmc.trace_step(spec, mu, P)
    bg = paving.batch_graph(g)
    los, his = [], []
    for _ in range(200):
        lo = [rnd.choice([0.3, 5.0, 30.0, 80.0]), rnd.choice([0.0, 0.2, 5.0, 20.0, 35.0]), rnd.uniform(-8, 4),
              rnd.choice([0.0, 2.0, 15.0, 30.0]), rnd.uniform(-1, 1), rnd.uniform(-6, 2)]
        w = rnd.choice([0.0, 0.05, 1.0, 5.0])
        hi = [x + w * rnd.random() for x in lo]
        hi[4], hi[5] = min(hi[4], 1.0), min(hi[5], 2.0)
        if rnd.random() < 0.3:
            lo[4], hi[4] = -1.0, 1.0
        los.append(lo)
        his.append(hi)
    lo_a, hi_a = np.array(los), np.array(his)
    vals = bg.evaluate([(lo_a[:, j], hi_a[:, j]) for j in range(6)], case_depth)
    checked = 0
    for r in range(len(los)):
        for _ in range(12):
            pt = [Fraction(lo_a[r, j]) if rnd.random() < 0.15 else Fraction(hi_a[r, j]) if rnd.random() < 0.15
                  else Fraction(rnd.uniform(lo_a[r, j], hi_a[r, j])) for j in range(6)]
            nxt = exact_step(spec, tuple(pt[:4]), pt[4], pt[5], mu)
            for s, x in zip(STATE, nxt, strict=True):
                lo_, hi_ = vals[g.outputs[s]][0][r], vals[g.outputs[s]][1][r]
                assert Fraction(lo_) <= x <= Fraction(hi_), (s, r, float(x), lo_, hi_)
                checked += 1
    assert checked == 200 * 12 * 4


def test_a_point_stays_a_point(bundled: specmod.CageSpec) -> None:
    """An exact state and exact inputs give enclosures a few ulps wide: no branch is
    hulled (the cage is silent: demand 0 = the policy's brake 0 decides "not
    intervened" exactly) and no value is counted twice."""
    got = _enclose(bundled, MU, [30.0, 5.0, -6.353, 15.0, 0.213, 0.432], [30.0, 5.0, -6.353, 15.0, 0.213, 0.432])
    for s, (lo, hi) in got.items():
        assert hi - lo < 1e-12, (s, lo, hi)


def test_a_braking_cage_overrides_every_throttle_in_intervals(full_brake: specmod.CageSpec) -> None:
    """TH <= 1.1 s < 10 s: the cage demands brake 1 whatever the action in [-1, 1]; "not
    intervened" means the policy brakes 1 itself, so the throttle is 0 on both branches.
    By hand, one step from a = 0: a' = (dt/tau)(-mu g - drag - rolling) <= 0.2 x -7.848
    = -1.57; an enclosure that let the throttle through would reach a' = +0.8."""
    got = _enclose(full_brake, MU, [20.0, 20.0, 0.0, 20.0, -1.0, 0.0], [22.0, 21.0, 0.0, 20.0, 1.0, 0.0])
    assert got["a"][1] < -1.57


def test_a_host_held_at_rest_stays_at_rest(always_brake: specmod.CageSpec) -> None:
    """v in [0, 0.2] under full braking: v' = max(v + a' dt, 0) with a' clamped at -v/dt
    (eq. (6)-(7)); from a in [-8, -4]: v + a' dt <= 0.2 - 0.04 x 4.8 < 0.01, and at v = 0
    the speed stays 0. This needs the case split on the clamp (case depth 1): as a plain
    atom the clamped a' loses its tie to v and the upper bound stays at 0.2."""
    moving = _enclose(always_brake, MU, [10.0, 0.0, -8.0, 0.0, -1.0, 0.0], [10.0, 0.2, -4.0, 0.0, 1.0, 0.0], 1)
    assert moving["v"][0] == 0.0 and moving["v"][1] < 0.01
    plain = _enclose(always_brake, MU, [10.0, 0.0, -8.0, 0.0, -1.0, 0.0], [10.0, 0.2, -4.0, 0.0, 1.0, 0.0], 0)
    assert plain["v"][1] >= 0.2
    rest = _enclose(always_brake, MU, [10.0, 0.0, -8.0, 0.0, -1.0, 0.0], [10.0, 0.0, -4.0, 0.0, 1.0, 0.0])
    assert rest["v"][0] == 0.0 and rest["v"][1] < 1e-300  # 0, rounded outward by at most a denormal


def test_initial_boxes_cover_the_box() -> None:
    lo, hi = paving.initial_boxes(FULL_BOX, (2, 2, 2))
    assert lo.shape == (8, 4)
    rnd = random.Random(0)
    for _ in range(200):
        v = Fraction(rnd.uniform(20, 25))
        th = Fraction(rnd.uniform(1.5, 2))
        cl = Fraction(rnd.uniform(0, 2))
        st = [th * v, v, Fraction(0), v - cl]
        assert any(all(Fraction(lo[r, j]) <= st[j] <= Fraction(hi[r, j]) for j in range(4)) for r in range(8))


def test_full_braking_cage_proved_to_the_horizon_where_both_have_stopped(full_brake: specmod.CageSpec) -> None:
    """(a) of the issue, over the whole stopping horizon. The box of test_bmc's
    known answer (v 20-25 m/s, TH 1.5-2 s, closing 0-2 m/s, mu 0.8, lead in [-6, 2]):
    the host braking fully from 25 m/s stops within 5 tau + 25 / (0.99 x 7.848) = 4.2 s,
    a lead braking at 6 m/s^2 within 25 / 6 = 4.2 s: 107 steps. By hand the gap stays
    above 30 - (closing <= 3.44 m/s over the 1.6 s both brake with the lag, then the
    host's shorter stop) > 18 m; the simulator's worst adversaries get 18.8 m. PROVED
    by the paving alone (z3 is off), every step 1..107."""
    n = bmc.stopping_horizon_steps(Fraction(25), MU, LeadBounds())
    assert n == 107
    r = bmc.bmc(full_brake, FULL_BOX, MU, config=BmcConfig(horizon_steps=n, use_z3=False))
    assert r.verdict is ProofVerdict.PROVED, r.reason
    assert r.method == "paving" and r.proved_steps == n
    assert r.stats["paving"]["proved_steps"] == n


def test_ten_seconds_at_25_hz_proved_within_the_default_budget(full_brake: specmod.CageSpec) -> None:
    """One query over 250 steps (10 s at 25 Hz) decided within the default budgets
    (a work budget of boxes; its time is measured by bench/bench_bmc.py, never asserted here).
    From 30 m/s at a 60 m gap, lead in [-3, 2] m/s^2, mu 0.8: the cage brakes fully
    from the first step (TH 2 s < 10 s), the host out-brakes the lead (7.85 against
    3 m/s^2), so the gap never closes. PROVED, by the paving."""
    box = InitialBox.point(gap_m=Fraction(60), v_host_mps=Fraction(30), v_lead_mps=Fraction(30))
    r = bmc.bmc(full_brake, box, MU, lead=LeadBounds(Fraction(-3), Fraction(2)),
                config=BmcConfig(horizon_steps=250))
    assert r.verdict is ProofVerdict.PROVED, r.reason
    assert r.method == "paving" and r.proved_steps == 250


def test_paving_never_proves_a_query_that_has_a_counterexample(never_brake: specmod.CageSpec) -> None:
    """A cage that never brakes, full throttle into a lead braking at 6 m/s^2 from a 30 m
    gap: a collision within 3 s. With the falsifiers off, paving and intervals must not
    prove the 100 steps; and the steps they do prove end before the real collision."""
    box = InitialBox.point(gap_m=Fraction(30), v_host_mps=Fraction(25), v_lead_mps=Fraction(25))
    ts = TransitionSystem(never_brake, box, MU, config=BmcConfig(horizon_steps=100))
    r = paving.prove(ts.graph, box, ts.input_enclosure, 100, budget=20_000)
    assert not r.proved
    cex = bmc.falsify(never_brake, box, MU, horizon_steps=100)
    assert cex is not None
    assert r.proved_steps < cex.steps


def test_search_falsifier_is_seeded_and_replays(bundled: specmod.CageSpec) -> None:
    """A cell of the bundled envelope whose risky corner survives the obvious adversaries
    (the lead braking at 3 m/s^2 then easing off catches the proportional TH cage): the
    random search finds a collision, the same seed finds the same one, and it replays."""
    box = InitialBox(v_host_mps=(Fraction(55, 2), Fraction(65, 2)), time_headway_s=(Fraction(7, 4), Fraction(9, 4)),
                     closing_mps=(Fraction(-3, 2), Fraction(3, 2)))
    mu, lead = Fraction(3, 5), LeadBounds(Fraction(-3), Fraction(2))
    assert bmc.falsify(bundled, box, mu, lead=lead, horizon_steps=250) is None
    seed = bmc.query_seed(bundled, box, mu, lead)
    a = bmc.search_falsify(bundled, box, mu, lead=lead, horizon_steps=250, candidates=2048, seed=seed)
    b = bmc.search_falsify(bundled, box, mu, lead=lead, horizon_steps=250, candidates=2048, seed=seed)
    assert a is not None and a == b
    assert box.contains(Fraction(a.gap_m), Fraction(a.v_host_mps), Fraction(a.v_lead_mps), Fraction(a.a_host_mps2))
    rep = bmc.replay(bundled, a)
    assert rep.verdict is ProofVerdict.REFUTED and rep.collided


def test_bundled_cages_let_a_host_at_rest_creep_into_a_stopped_lead(bundled: specmod.CageSpec) -> None:
    """A finding about the paper's rules: at rest TH = TTC = +inf, so neither cage brakes
    and the policy may drive off; creeping up, the TTC cage brakes only in proportion
    and releases again. Host and lead at rest 2-3 m apart, the policy at full throttle:
    contact after about 12 s. REFUTED, and it replays (in exact interval arithmetic too)."""
    box = InitialBox(v_host_mps=(Fraction(0), Fraction(0)), gap_m=(Fraction(2), Fraction(3)),
                     closing_mps=(Fraction(0), Fraction(0)))
    r = bmc.bmc(bundled, box, MU, config=BmcConfig(horizon_steps=750))
    assert r.verdict is ProofVerdict.REFUTED and r.counterexample is not None
    assert r.replay is not None and r.replay.collided
    assert 200 < r.counterexample.steps < 750
    assert all(x == 1.0 for x in r.counterexample.actions)
