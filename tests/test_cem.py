"""The cross-entropy falsifier: it refutes an envelope cell the built-in falsifiers left
unknown (a collision certified in exact arithmetic and replayed in the simulator), it is
a function of its seed and budget, and it never claims a collision where none is."""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import pytest

from cageverify import spec as specmod
from cageverify.analysis import bmc, envelope
from cageverify.analysis.bmc import InitialBox, LeadBounds
from cageverify.analysis.bmc.cem import CemBudget, cem_falsify
from cageverify.prover import ProofVerdict

TOY = Path(__file__).resolve().parent / "specs" / "toy"


def _cell(v: int, th: int, closing: int, mu: Fraction, decel: int) -> tuple[InitialBox, Fraction, LeadBounds]:
    grid = envelope.EnvelopeGrid()
    for c in grid.cell_params():
        if (c["v_host_mps"], c["time_headway_s"], c["closing_mps"], c["friction"], c["lead_decel_mps2"]) == (
                v, th, closing, mu, decel):
            return grid.box(c), c["friction"], LeadBounds(-c["lead_decel_mps2"], grid.lead_a_max_mps2)
    raise AssertionError("no such cell")


def test_an_unknown_cell_of_the_paper_envelope_is_refuted_and_certified() -> None:
    """v 25, TH 2, closing 0, mu 0.8, lead down to -3: unknown in the committed envelope
    (falsifier, random search and z3 all failed); a review found a collision near step 226."""
    spec = specmod.resolve(None)
    box, mu, lead = _cell(25, 2, 0, Fraction(4, 5), 3)
    assert bmc.search_falsify(spec, box, mu, lead=lead, horizon_steps=250, candidates=512, seed=0) is None
    out = cem_falsify(spec, box, mu, lead=lead, horizon_steps=250, seed=0)
    cex = out.counterexample
    assert cex is not None and out.min_ttc_s == float("-inf") and 150 < cex.steps <= 250
    assert bmc.certify_collision(spec, cex) is True  # the exact real-arithmetic model collides
    assert bmc.replay(spec, cex).verdict is ProofVerdict.REFUTED
    again = cem_falsify(spec, box, mu, lead=lead, horizon_steps=250, seed=0)
    assert again == out  # a function of the query, the budget and the seed
    g, v, vl, a = cex.gap_m, cex.v_host_mps, cex.v_lead_mps, cex.a_host_mps2
    assert box.v_host_mps[0] <= Fraction(v) <= box.v_host_mps[1] and box.a_host_mps2[0] <= Fraction(a) <= box.a_host_mps2[1]
    th = box.time_headway_s
    assert th is not None and th[0] * Fraction(v) <= Fraction(g) <= th[1] * Fraction(v)
    assert box.closing_mps[0] <= Fraction(v) - Fraction(vl) <= box.closing_mps[1]
    assert all(-1 <= x <= 1 for x in cex.actions)
    assert all(float(lead.a_min_mps2) <= x <= float(lead.a_max_mps2) for x in cex.lead_accels_mps2)


def test_a_cage_that_always_brakes_fully_is_never_refuted() -> None:
    """Always full braking from 50 m at equal speeds: no collision exists, so the search
    spends its whole budget and returns none."""
    spec = specmod.load(TOY / "always_brake.toml")
    box = InitialBox.point(gap_m=50, v_host_mps=25, v_lead_mps=25)
    budget = CemBudget(population=64, rounds=3, elite=8)
    out = cem_falsify(spec, box, Fraction(4, 5), lead=LeadBounds(Fraction(-6), Fraction(2)), horizon_steps=100,
                      budget=budget, seed=3)
    assert out.counterexample is None and out.candidates == budget.candidates == 192 and out.rounds == 3
    assert out.min_ttc_s > 0


@pytest.mark.parametrize("kw", [dict(elite=0), dict(population=8), dict(rounds=0), dict(segments=0),
                                dict(population=32, elite=32)])
def test_a_budget_that_is_no_search_is_refused(kw) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match="not a cross-entropy budget"):
        CemBudget(**kw)
