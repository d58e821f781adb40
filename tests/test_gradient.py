"""The gradient search: it descends the smallest gap through the torch backend of the step,
finds collisions a timid start does not have, replays them, never refutes a safe query,
and is the same on every run."""

from __future__ import annotations

from fractions import Fraction as F
from pathlib import Path

import pytest

from cageverify.analysis.bmc import BmcConfig, InitialBox, LeadBounds, bmc
from cageverify.analysis.bmc import pipeline as pipe
from cageverify.analysis.bmc.cem import (
    Candidate,
    CemBudget,
    CemOutcome,
    cem_budgets,
    cem_falsify,
    cem_search,
)
from cageverify.analysis.bmc.counterexample import replay
from cageverify.analysis.bmc.gradient import GradientBudget, gradient_falsify
from cageverify.analysis.envelope import ENVELOPE_CONFIG, EnvelopeGrid
from cageverify.analysis.query import BmcInputError, query_seed
from cageverify.prover.engine import ProofVerdict
from cageverify.spec import load, resolve

TOY = Path(__file__).parent / "specs" / "toy"
N = 75  # 3 s at 25 Hz
BOX = InitialBox(v_host_mps=(F(20), F(22)), time_headway_s=(F(1), F(3, 2)), closing_mps=(F(0), F(1)))
LEAD = LeadBounds(a_min_mps2=F(-6))
#: a start with no collision in it: the host braking, the lead accelerating
TIMID = Candidate((0.5, 0.5, 0.5, 0.5), (-1.0,) * N, (2.0,) * N)


@pytest.mark.slow
def test_descent_finds_a_collision_the_start_does_not_have_and_it_replays() -> None:
    spec = resolve(None)
    out = gradient_falsify(spec, BOX, F(4, 5), [TIMID], lead=LEAD, budget=GradientBudget(starts=1, steps=40),
                           cage=False)
    assert out.counterexample is not None and out.steps > 0  # the start itself is safe
    assert out.min_gap_m <= 0
    cex = out.counterexample
    assert len(cex.actions) == len(cex.lead_accels_mps2) == cex.steps <= N
    assert all(-1 <= x <= 1 for x in cex.actions) and all(-6 <= x <= 2 for x in cex.lead_accels_mps2)
    assert 20 <= cex.v_host_mps <= 22 and 1 <= cex.gap_m / cex.v_host_mps <= 1.5
    rep = replay(spec, cex, cage=False)
    assert rep.verdict is ProofVerdict.REFUTED and rep.certified is True
    again = gradient_falsify(spec, BOX, F(4, 5), [TIMID], lead=LEAD, budget=GradientBudget(starts=1, steps=40),
                             cage=False)
    assert again == out  # no randomness: the same descent every run


@pytest.mark.slow
def test_descent_never_refutes_a_proved_query() -> None:
    # the always-braking cage is proved safe here (tests/test_reach.py): nothing to find
    spec = load(TOY / "always_brake.toml")
    box = InitialBox(v_host_mps=(F(25), F(25)), time_headway_s=(F(2), F(2)), closing_mps=(F(0), F(0)))
    start = Candidate((0.0, 0.0, 0.0, 1.0), (1.0,) * N, (-6.0,) * N)
    out = gradient_falsify(spec, box, F(4, 5), [start], lead=LEAD, budget=GradientBudget(starts=1, steps=5))
    assert out.counterexample is None and out.min_gap_m > 0 and out.steps == 5 and out.rollouts == 11


@pytest.mark.slow
def test_bmc_reaches_the_descent_where_the_searches_found_nothing(monkeypatch: pytest.MonkeyPatch) -> None:
    spec = load(TOY / "never_brake.toml")
    seen: list[BmcConfig] = []

    def weak_cem(*a: object, **_kw: object) -> CemOutcome:
        seen.append(a[3])  # type: ignore[arg-type]
        return CemOutcome(None, 16, float("inf"), 1, (TIMID,))

    monkeypatch.setattr(pipe, "falsify", lambda *_a, **_k: None)
    monkeypatch.setattr(pipe, "search_falsify", lambda *_a, **_k: None)
    monkeypatch.setattr(pipe, "cem_search", weak_cem)
    cfg = BmcConfig(horizon_steps=N, gradient_steps=40, zonotope_runs=0, paving_budget=0, use_z3=False)
    res = bmc(spec, BOX, F(4, 5), lead=LEAD, config=cfg)
    assert res.verdict is ProofVerdict.REFUTED and res.method == "gradient"
    assert res.replay is not None and res.replay.certified is True
    assert 0 < res.work["gradient_rollouts"] <= 16 * 41
    assert res.budget["gradient_rollouts"] == 16 * 40
    assert seen == [cfg]
    off = bmc(spec, BOX, F(4, 5), lead=LEAD, config=BmcConfig(horizon_steps=N, zonotope_runs=0, paving_budget=0,
                                                                use_z3=False))
    assert off.verdict is ProofVerdict.UNKNOWN and "gradient_rollouts" not in off.work  # off by default


def test_cross_entropy_search_hands_its_best_candidates_on() -> None:
    spec = resolve(None)
    box = InitialBox(v_host_mps=(F(25), F(25)), time_headway_s=(F(3), F(3)), closing_mps=(F(-3), F(-3)))
    out = cem_falsify(spec, box, F(1), lead=LeadBounds(a_min_mps2=F(-3)), horizon_steps=50,
                      budget=CemBudget(population=32, rounds=2, elite=4, segments=5), seed=3)
    assert out.counterexample is None and len(out.elite) == 4
    for c in out.elite:
        assert all(0 <= x <= 1 for x in c.u)
        assert len(c.actions) == len(c.lead_accels_mps2) == 50
        assert all(-1 <= x <= 1 for x in c.actions) and all(-3 <= x <= 2 for x in c.lead_accels_mps2)
        assert len(set(c.actions)) <= 5  # piecewise constant over the segments


def test_budgets_are_checked() -> None:
    with pytest.raises(ValueError):
        GradientBudget(steps=0)
    with pytest.raises(ValueError):
        GradientBudget(lr=0)
    for bad in ({"gradient_steps": -1}, {"cem_population": 8}, {"cem_segments": 0}, {"gradient_steps": True}):
        with pytest.raises(BmcInputError, match=next(iter(bad))):
            BmcConfig(**bad)
    assert cem_budgets(BmcConfig()) == [CemBudget()]  # the query's default search is the one before
    assert cem_budgets(BmcConfig(cem_rounds=0)) == []
    # a larger search runs after the default one, so it refutes whatever the default refutes
    assert cem_budgets(ENVELOPE_CONFIG) == [CemBudget(), CemBudget(population=512, rounds=24, elite=48, segments=10)]
    assert cem_budgets(BmcConfig(cem_rounds=2, cem_population=512)) == [
        CemBudget(rounds=2), CemBudget(population=512, rounds=2, elite=48)]


@pytest.mark.slow
def test_the_larger_search_keeps_what_the_default_refutes() -> None:
    # cell 410 of the envelope (v 10, TH 2, closing 0, mu 0.8, lead -6): the default search
    # (8 x 256 x 6) refutes it at step 191; the 24 x 512 x 10 search alone did not
    grid = EnvelopeGrid()
    c = grid.cell_params()[410]
    assert (c["v_host_mps"], c["time_headway_s"], c["closing_mps"], c["friction"], c["lead_decel_mps2"]) == (
        10, 2, 0, F(4, 5), 6)
    box, lead = grid.box(c), LeadBounds(a_min_mps2=-c["lead_decel_mps2"], a_max_mps2=grid.lead_a_max_mps2)
    spec = resolve(None)
    seed = query_seed(spec, box, c["friction"], lead)
    default = cem_falsify(spec, box, c["friction"], lead=lead, budget=CemBudget(), seed=seed)
    assert default.counterexample is not None and default.counterexample.steps == 191
    got = cem_search(spec, box, c["friction"], ENVELOPE_CONFIG, seed=seed, lead=lead)
    assert got.counterexample == default.counterexample and got.candidates == default.candidates
