"""Bounded model checking of the caged closed loop: known answers worked out by hand.

Toy cages live in ``tests/specs/toy/``. Each known answer below is derived in
its test's docstring from the dynamics of ``cageverify/sim/dynamics.py``
(actuator lag tau = 0.2 s, dt = 0.04 s, brake 1 = mu g, the lead's deceleration
capped at mu g) and checked against what the BMC says, and every counterexample
is replayed through the simulator, where it must collide.

Sorted by cost: input errors and encodings first, then the queries.
"""

from __future__ import annotations

import random
from fractions import Fraction

import numpy as np
import pytest
import z3

from cageverify import spec as specmod
from cageverify.analysis import bmc
from cageverify.analysis.bmc import (
    BmcConfig,
    BmcInputError,
    Counterexample,
    InitialBox,
    InvariantCandidate,
    InvariantDomain,
    LeadBounds,
    TransitionSystem,
)
from cageverify.analysis.bmc.encoding import symbol_at
from cageverify.analysis.z3work import z3_rational
from cageverify.errors import InputError
from cageverify.ops import ExactOps
from cageverify.prover.engine import ProofVerdict
from cageverify.sim import scenario as scenmod
from cageverify.sim.dynamics import VehicleParams
from cageverify.sim.lead import LeadParams
from cageverify.sim.loop import RewardParams, closed_loop
from cageverify.sim.policies import ReplayPolicy
from cageverify.sim.rollout import rollout
from tests.conftest import REPO, SPECS_DIR

TOY = SPECS_DIR / "toy"
MU = Fraction(4, 5)
P = VehicleParams()
MU_G = MU * P.gravity_mps2  # 7.848 m/s^2


class _ExactWithInf(ExactOps):
    def posinf(self) -> float:
        return float("inf")


def exact_step(spec: specmod.CageSpec, state: tuple[Fraction, ...], action: Fraction, a_lead: Fraction,
               mu: Fraction = MU) -> tuple[Fraction, ...]:
    """One closed-loop step in exact rationals (the simulator's function, scripted lead)."""
    one = Fraction(1)
    out = closed_loop(_ExactWithInf(), spec, P, RewardParams(), *state, action, a_lead, one, mu, one,
                      lead=LeadParams())
    return tuple(out[k] for k in ("gap_m", "v_host_mps", "a_host_mps2", "v_lead_mps"))


# ------------------------------------------------------------------ input and encoding


@pytest.mark.parametrize("make", [
    lambda: InitialBox(v_host_mps=(Fraction(26), Fraction(25)), gap_m=(Fraction(10), Fraction(20))),
    lambda: InitialBox(v_host_mps=(Fraction(25), Fraction(25)), gap_m=(Fraction(0), Fraction(20))),
    lambda: InitialBox(v_host_mps=(Fraction(25), Fraction(25))),
    lambda: InitialBox(v_host_mps=(Fraction(5), Fraction(5)), gap_m=(Fraction(9), Fraction(9)),
                       closing_mps=(Fraction(6), Fraction(6))),
    lambda: LeadBounds(Fraction(1), Fraction(0)),
    lambda: LeadBounds(Fraction(-20), Fraction(0)),
    lambda: BmcConfig(horizon_steps=0),
    lambda: BmcConfig(margin_m=Fraction(-1)),
    lambda: bmc.check_friction(0),
    lambda: bmc.check_friction("1.5"),
])
def test_bad_queries_are_input_errors(make) -> None:
    with pytest.raises(BmcInputError) as err:
        make()
    assert isinstance(err.value, InputError)


def test_encoders_return_time_indexed_formulas(bundled: specmod.CageSpec) -> None:
    """pysmt style: init/trans/bad are formulas over v@k; nothing is decided by encoding."""
    box = InitialBox(v_host_mps=(Fraction(24), Fraction(26)), time_headway_s=(Fraction(2), Fraction(2)))
    ts = TransitionSystem(bundled, box, MU)
    init, trans = ts.init(), ts.trans(0)
    assert all(isinstance(f, z3.BoolRef) for f in init + trans)
    names = {str(d) for f in trans for d in z3.z3util.get_vars(f)}
    assert {"gap@0", "v@0", "a@0", "v_lead@0", "action@0", "a_lead@0", "gap@1", "v@1", "a@1", "v_lead@1"} <= names
    same = z3.Solver()
    same.add(ts.bad(3, Fraction(1, 20)) != (z3.Real("gap@3") <= z3.Q(-1, 20)))
    assert same.check() == z3.unsat  # Bad(s@3): gap@3 <= -margin
    with pytest.raises(Exception, match="trans"):
        ts.trans(5)  # the unrolling is built step by step


def test_relaxed_step_admits_the_exact_successor(bundled: specmod.CageSpec) -> None:
    """Soundness of the over-approximation: for concrete states and inputs (near the cage
    bounds, at rest, closing ~ 0, contact), the exact successor (ExactOps through
    closed_loop) satisfies the relaxed z3 step, and lies in the interval enclosure."""
    rng = random.Random(7)
    states = [(Fraction(40), Fraction(25), Fraction(0), Fraction(25)),
              (Fraction(8, 5) * 20, Fraction(20), Fraction(3), Fraction(18)),   # TH exactly at a bound
              (Fraction(1, 10), Fraction(0), Fraction(0), Fraction(0)),           # at rest, tiny gap
              (Fraction(5), Fraction(1, 3), Fraction(-7), Fraction(1, 3)),        # closing exactly 0
              (Fraction(-1, 100), Fraction(12), Fraction(1), Fraction(3))]        # contact
    for _ in range(12):
        states.append((Fraction(rng.randint(1, 4000), 40), Fraction(rng.randint(0, 1500), 40),
                       Fraction(rng.randint(-320, 160), 40), Fraction(rng.randint(0, 1500), 40)))
    for st in states:
        for action, a_lead in ((Fraction(1), Fraction(-6)), (Fraction(-3, 10), Fraction(2)),
                               (Fraction(rng.randint(-100, 100), 100), Fraction(rng.randint(-60, 20), 10))):
            nxt = exact_step(bundled, st, action, a_lead)
            half = Fraction(1, 2)
            ts = TransitionSystem(bundled, InitialBox.point(gap_m=1, v_host_mps=1, v_lead_mps=1), MU)
            ts.enclosures[0] = {"gap": bmc.Interval.span(st[0] - 1, st[0] + 1),
                                "v": bmc.Interval.span(max(st[1] - half, Fraction(0)), st[1] + half),
                                "a": bmc.Interval.span(st[2] - 1, st[2] + 1),
                                "v_lead": bmc.Interval.span(max(st[3] - half, Fraction(0)), st[3] + half)}
            s = z3.SolverFor("QF_LRA")
            s.add(*ts.trans(0))
            for name, x in zip(bmc.STATE, st, strict=True):
                s.add(symbol_at(name, 0) == z3_rational(x))
            for name, x in zip(bmc.STATE, nxt, strict=True):
                s.add(symbol_at(name, 1) == z3_rational(x))
            s.add(symbol_at("action", 0) == z3_rational(action), symbol_at("a_lead", 0) == z3_rational(a_lead))
            assert s.check() == z3.sat, (st, action, a_lead, nxt)
            for name, x in zip(bmc.STATE, nxt, strict=True):
                enc = ts.enclosures[1][name]
                assert enc.lo <= x <= enc.hi, (name, st, action, a_lead, x, enc)


def test_stopping_horizon_by_hand() -> None:
    """25 m/s, mu 0.8, lead at -6: host 5 tau + 25 / (0.99 x 7.848) = 1 + 3.2177 s,
    lead 25 / 6 = 4.1667 s; the larger, 4.2177 s = 105.4 steps, rounds up to 106, plus 1."""
    assert bmc.stopping_horizon_steps(Fraction(25), MU, LeadBounds()) == 107


# ------------------------------------------------------------------ known answers


def test_full_braking_cage_is_proved_for_a_box(full_brake: specmod.CageSpec) -> None:
    """(a) PROVED. Cage: brake 1.0 for TH <= 10 s. Box: v in [20, 25] m/s, TH in
    [1.5, 2] s (gap in [30, 50] m), closing in [0, 2] m/s, a = 0; mu 0.8; lead in
    [-6, 2] m/s^2; 40 steps (1.6 s). By hand:

    * the cage brakes fully at every step: the host decelerates at most
      mu g + drag + rolling < 7.85 + 0.17 + 0.12 < 8.2 m/s^2, so v >= 20 - 8.2 x 1.6
      = 6.9 m/s; the lead gains on the host at most 2 + 8.2 = 10.2 m/s^2, so the
      gap grows by at most 10.2 x 1.6^2 / 2 = 13.1 m: TH <= (50 + 13.1) / 6.9 = 9.2 < 10;
    * so the brake is 1 whatever the policy does, and the closing speed
      c = v - v_lead (<= 2 at the start) can only rise while the lagged host
      deceleration is below the lead's 6 m/s^2, i.e. while 7.85 (1 - 0.8^k) < 6,
      k <= 6 steps: c <= 2 + 6 x 0.24 = 3.44 m/s throughout;
    * the gap loses at most 3.44 x 1.6 = 5.5 m < 30 m. No collision: PROVED, by
      the intervals and by z3 alone.
    """
    box = InitialBox(v_host_mps=(Fraction(20), Fraction(25)), time_headway_s=(Fraction(3, 2), Fraction(2)),
                     closing_mps=(Fraction(0), Fraction(2)))
    for cfg in (BmcConfig(horizon_steps=40),
                BmcConfig(horizon_steps=40, use_intervals=False, falsify=False, paving_budget=0,
                          zonotope_runs=0, z3_rlimit=200_000_000)):
        r = bmc.bmc(full_brake, box, MU, config=cfg)
        assert r.verdict is ProofVerdict.PROVED, r.reason
        assert r.proved_steps == 40 and r.counterexample is None
        assert "every initial state in the box" in r.statement and "1..40" in r.statement
    assert r.method == "z3"


def test_lag_alone_collides_when_the_lead_brakes_as_hard(full_brake: specmod.CageSpec) -> None:
    """The same cage, but a lead that brakes as hard as the host can (a_min = -12 is
    capped at mu g) and a 2-2.5 m gap at 25 m/s (TH ~ 0.1 s: the cage brakes from
    the first step). The host's brake ramps in with the lag, so the closing speed
    rises to about mu g (tau - dt) = 7.85 x 0.16 = 1.26 m/s and stays there while
    both brake for 25 / 7.85 = 3.2 s: about 4 m lost > 2.5 m. REFUTED, and it replays."""
    box = InitialBox(v_host_mps=(Fraction(25), Fraction(25)), gap_m=(Fraction(2), Fraction(5, 2)))
    r = bmc.bmc(full_brake, box, MU, lead=LeadBounds(Fraction(-12), Fraction(2)),
                config=BmcConfig(horizon_steps=150))
    assert r.verdict is ProofVerdict.REFUTED
    cex = r.counterexample
    assert cex is not None and r.replay is not None and r.replay.collided
    assert box.contains(Fraction(cex.gap_m), Fraction(cex.v_host_mps), Fraction(cex.v_lead_mps),
                        Fraction(cex.a_host_mps2))
    assert cex.steps * 0.04 < 3.5  # before the host could have stopped


def test_never_braking_cage_is_refuted_by_the_obvious_counterexample(never_brake: specmod.CageSpec,
                                                                     tmp_path) -> None:
    """(b) REFUTED. Both at 25 m/s, gap 50 m, mu 0.8, the lead brakes at -6 m/s^2.
    Full throttle at 25 m/s gives min(4, 110 kW / (1500 kg x 25 m/s)) = 2.93 m/s^2
    less drag and rolling (0.29) = 2.64 m/s^2, reached through the lag (tau = 0.2 s).
    Gap: 50 - (2.64 + 6) t^2 / 2 = 0 at t = 3.4 s, plus the lag's delay ~0.2 s: about
    3.6 s = 90 steps, the lead still moving (it stops at 4.17 s)."""
    box = InitialBox.point(gap_m=50, v_host_mps=25, v_lead_mps=25)
    r = bmc.bmc(never_brake, box, MU, replay_dir=tmp_path / "cex")
    assert r.verdict is ProofVerdict.REFUTED and r.method == "falsifier"
    cex = r.counterexample
    assert cex is not None
    assert set(cex.actions) == {1.0}  # the policy at full throttle
    assert set(cex.lead_accels_mps2) == {-6.0}  # the lead at full braking
    assert 80 <= cex.steps <= 95
    assert r.replay is not None and r.replay.collided and r.replay.collision_step == cex.steps
    assert r.replay.certified is True  # and in exact real arithmetic too
    assert {p.name for p in (tmp_path / "cex").iterdir()} >= {"scenario.toml", "actions.npy",
                                                                "counterexample.json", "replay.parquet"}


def test_z3_refutes_a_short_collision_on_its_own(never_brake: specmod.CageSpec) -> None:
    """Without the falsifier, z3 finds a near collision itself: 25 m/s into a lead at
    20 m/s, gap 2 m: closing 5 m/s and growing under full throttle, so contact within
    2 / 5 = 0.4 s = 10 steps, asked at step 12. z3's model replays in the simulator."""
    box = InitialBox.point(gap_m=2, v_host_mps=25, v_lead_mps=20)
    r = bmc.bmc(never_brake, box, MU, config=BmcConfig(horizon_steps=12, falsify=False, use_intervals=False,
                                                      paving_budget=0, check_every=12,
                                                      z3_rlimit=200_000_000))
    assert r.verdict is ProofVerdict.REFUTED and r.method == "z3", r.reason
    cex = r.counterexample
    assert cex is not None and cex.steps <= 12 and cex.source == "z3"
    assert cex.model_gaps_m[-1] <= -0.05  # asked with the margin first
    assert r.replay is not None and r.replay.collided and r.replay.certified is True


def test_counterexamples_replay_and_tampered_ones_are_errors(never_brake: specmod.CageSpec, tmp_path) -> None:
    """(c) The written scenario and actions reproduce the collision through rollout;
    the same counterexample with the policy braking instead, or the lead accelerating,
    does not collide and is caught as ERROR (a claimed counterexample that is not one)."""
    box = InitialBox.point(gap_m=50, v_host_mps=25, v_lead_mps=25)
    r = bmc.bmc(never_brake, box, MU)
    cex = r.counterexample
    assert cex is not None
    paths = bmc.write_counterexample(cex, tmp_path / "c")
    scn, actions = bmc.load_counterexample(tmp_path / "c")
    assert np.array_equal(scn.lead_accel(0.04), np.asarray(cex.lead_accels_mps2))
    assert np.array_equal(actions, np.asarray(cex.actions))
    assert Counterexample.from_json(__import__("json").loads(paths["json"].read_text())) == cex
    rows = rollout(ReplayPolicy(actions), scenarios=[scn], spec=never_brake, cage_enabled=True)
    assert rows[0].collided and rows[0].steps == cex.steps
    braking = Counterexample(**{**cex.__dict__, "actions": tuple(-1.0 for _ in cex.actions)})
    rep = bmc.replay(never_brake, braking)
    assert rep.verdict is ProofVerdict.ERROR and not rep.collided and "does not collide" in (rep.reason or "")
    fleeing = Counterexample(**{**cex.__dict__, "lead_accels_mps2": tuple(2.0 for _ in cex.actions)})
    assert bmc.replay(never_brake, fleeing).verdict is ProofVerdict.ERROR


def test_bundled_cage_realistic_cell_collides(bundled: specmod.CageSpec) -> None:
    """(d) The paper's cages at 25 m/s, TH 2 s, closing 0, mu 0.8, the lead braking at
    -6 m/s^2: REFUTED. Full throttle runs the host into TH < 1.6 s before the TH cage
    brakes at all (0.2 at 1.6 s, the published discontinuity), and the TTC cage's
    partial braking comes too late. The same finding in the bundled scenario file
    (the lead brakes at t = 2 s) is reproduced by a full-throttle replay."""
    box = InitialBox(v_host_mps=(Fraction(25), Fraction(25)), time_headway_s=(Fraction(2), Fraction(2)))
    r = bmc.bmc(bundled, box, MU)
    assert r.verdict is ProofVerdict.REFUTED
    cex = r.counterexample
    assert cex is not None and r.replay is not None and r.replay.collided and r.replay.certified is True
    assert (cex.gap_m, cex.v_host_mps, cex.v_lead_mps) == (50.0, 25.0, 25.0)
    scn = scenmod.load(REPO / "cageverify" / "scenarios" / "lead_emergency_stop.toml")
    rows = rollout(ReplayPolicy(np.ones(scn.steps(0.04))), scenarios=[scn], spec=bundled, cage_enabled=True)
    assert rows[0].collided


# ------------------------------------------------------------------ invariants


def _closing_candidate() -> InvariantCandidate:
    return InvariantCandidate("not_closing", "v <= v_lead", lambda ops, gap, v, a, vl: ops.le(v, vl))


def test_invariant_proved_for_an_always_braking_cage(always_brake: specmod.CageSpec) -> None:
    """By hand: the cage brakes fully at every state, so with a <= 0 the next
    a' = 0.8 a - 0.2 (mu g + resistance) <= 0 and v' <= v; a lead that never brakes
    (a in [0, 2]) has v_lead' >= v_lead. So v <= v_lead and a <= 0 are preserved and
    the gap never shrinks: PROVED, unbounded."""
    r = bmc.check_invariant(always_brake, _closing_candidate(), MU,
                            domain=InvariantDomain(a_host_mps2=(None, Fraction(0))),
                            lead=LeadBounds(Fraction(0), Fraction(2)))
    assert r.verdict is ProofVerdict.PROVED, r.reason
    assert "ever" in r.statement


def test_invariant_refuted_for_a_never_braking_cage(never_brake: specmod.CageSpec) -> None:
    """The same candidate without a cage: the policy throttles, a > 0. The violation
    is re-checked here, one exact step through closed_loop."""
    dom = InvariantDomain(a_host_mps2=(None, Fraction(0)))
    r = bmc.check_invariant(never_brake, _closing_candidate(), MU, domain=dom,
                            lead=LeadBounds(Fraction(0), Fraction(2)))
    assert r.verdict is ProofVerdict.REFUTED and r.counterexample is not None
    c = {k: Fraction(v) for k, v in r.counterexample.items()}
    st = (c["gap"], c["v"], c["a"], c["v_lead"])
    nxt = exact_step(never_brake, st, c["action"], c["a_lead"])
    assert st[1] <= st[3] and st[2] <= 0 and st[0] > 0
    assert not (nxt[1] <= nxt[3] and nxt[2] <= 0)


def test_vacuous_invariant_is_never_proved(always_brake: specmod.CageSpec) -> None:
    cand = InvariantCandidate("impossible", "gap <= -1",
                              lambda ops, gap, v, a, vl: ops.le(gap, ops.const(Fraction(-1))))
    r = bmc.check_invariant(always_brake, cand, MU)
    assert r.verdict is ProofVerdict.UNKNOWN and "vacuous" in (r.reason or "")


def test_stopping_candidate_is_refuted_where_a_host_at_rest_creeps(full_brake: specmod.CageSpec) -> None:
    """A TH cage brakes nothing at rest (TH = +inf): a host stopped with a positive
    acceleration left in the lag moves off, so the RSS-style candidate is not
    inductive for it. z3's violation is at rest with a > 0."""
    r = bmc.check_invariant(full_brake, bmc.stopping_candidate(MU, margin_m=Fraction(1, 2)), MU,
                            domain=InvariantDomain(v_host_mps=(Fraction(0), Fraction(70)),
                                                   a_host_mps2=(Fraction(-20), Fraction(4))))
    assert r.verdict is ProofVerdict.REFUTED and r.counterexample is not None
    assert Fraction(r.counterexample["v"]) == 0 and Fraction(r.counterexample["a"]) > 0


def test_stopping_candidate_counts_a_host_at_rest_that_the_lag_moves_off(always_brake: specmod.CageSpec) -> None:
    """At rest, the lag still holding a > mu g dt / t_l (1.962 m/s^2 at mu 0.8) moves a fully
    braking host off: the candidate must count its stopping distance there (an earlier
    version took V = 0 at rest, and z3 refuted it for a cage that always brakes at
    a = 3.489). By hand, the exact step under full braking: a' = 0.8 a - 0.2 (mu g + ...)."""
    cand = bmc.stopping_candidate(MU, margin_m=Fraction(1, 2))
    ex = ExactOps()
    gap, vl = Fraction(5, 8), Fraction(0)
    for a, moves in ((Fraction(3489, 1000), True), (Fraction(19, 10), False), (Fraction(0), False)):
        nxt = exact_step(always_brake, (gap, Fraction(0), a, vl), Fraction(0), Fraction(0))
        assert (nxt[1] > 0) is moves  # the threshold is where the host really moves off
        assert bool(cand.holds(ex, gap, Fraction(0), a, vl)) is (not moves)  # V > 0 needs more than the margin


def test_the_always_braking_cage_is_safe_forever(always_brake: specmod.CageSpec) -> None:
    """The known answer of the unbounded tool: a cage that brakes fully is proved safe
    forever from every state of the stopping-distance candidate (gap + v_l^2/12 - v_l/50
    >= V^2/12 + V/50 + 1/2 at mu 0.8, the lead braking at up to 6 m/s^2), by parts; by
    hand (stopping_candidate's docstring): V falls by mu g dt >= d dt a step, so H falls by
    V dt, at least what the host drives; L falls by at most what the lead drives. The
    proof is then sampled: exact steps from states inside stay inside."""
    lead = LeadBounds(Fraction(-6), Fraction(2))
    cand = bmc.stopping_candidate(MU, lead, margin_m=Fraction(1, 2))
    r = bmc.check_invariant(always_brake, cand, MU, lead=lead)
    assert r.verdict is ProofVerdict.PROVED and r.method == "by parts", r.reason
    assert [x["part"] for x in r.parts if x["answer"] == "proved"] == ["lead", "host", "gap", "domain"]
    assert "no collision, ever" in r.statement and "gap > 0, v >= 0, v_lead >= 0, a <= 4" in r.statement
    ex, dom, rng = ExactOps(), InvariantDomain(), random.Random(5)
    inside = 0
    for _ in range(400):
        st = (Fraction(rng.randint(1, 4000), 40), Fraction(rng.randint(0, 1200), 40),
              Fraction(rng.randint(-400, 160), 40), Fraction(rng.randint(0, 1200), 40))
        if not (cand.holds(ex, *st) and dom.holds(ex, *st)):
            continue
        inside += 1
        for _ in range(5):
            st = exact_step(always_brake, st, Fraction(rng.randint(-4, 4), 4), Fraction(rng.randint(-24, 8), 4))
            assert cand.holds(ex, *st) and dom.holds(ex, *st) and st[0] > 0
    assert inside > 50


def test_a_failing_part_leaves_the_decision_to_the_whole_step(full_brake: specmod.CageSpec) -> None:
    """The TH cage brakes nothing where TH > 10 s, so the host's part is violated (parts
    are only sufficient); the whole step then refutes the candidate at rest, as before."""
    r = bmc.check_invariant(full_brake, bmc.stopping_candidate(MU, margin_m=Fraction(1, 2)), MU)
    assert r.verdict is ProofVerdict.REFUTED and r.method == "one step"
    assert any(x["part"] == "host" and x["answer"] == "violated" for x in r.parts)
    assert r.counterexample is not None and Fraction(r.counterexample["v"]) == 0
