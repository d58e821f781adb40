"""Regression tests for the false proofs of issue 13 and what made verdicts depend on load.

* stale constants: a table keyed by ``id(graph.nodes)`` handed a freed graph's
  constants (another friction's mu g) to a new graph at the same address;
* caches keyed by the spec's file hash and name: a spec built in code with
  ``dataclasses.replace`` got another spec's traced step;
* refutations certified in the float64 simulator only (the exact re-simulation
  could not decide the stop clamp at v = 0);
* budgets in seconds: a slower clock must not change any verdict.
"""

from __future__ import annotations

import dataclasses
import json
import time
from fractions import Fraction

import numpy as np
import pytest

from cageverify import spec as specmod
from cageverify.analysis import bmc, certify, envelope, paving
from cageverify.analysis.bmc import BmcConfig, InitialBox, LeadBounds
from cageverify.analysis.bmc.counterexample import certify_by_intervals
from cageverify.ops import ExactOps
from cageverify.prover.engine import ProofVerdict
from cageverify.sim.dynamics import VehicleParams
from cageverify.sim.lead import LeadParams
from cageverify.sim.loop import RewardParams, closed_loop

from .conftest import REPO

MU = Fraction(4, 5)
TARGET = InitialBox.point(gap_m=50, v_host_mps=25, v_lead_mps=25)


def test_stale_constants_of_a_freed_graph_never_prove_a_collision(never_brake: specmod.CageSpec) -> None:
    """The issue's reproduction: 65 queries at mu = 0.1 (each a new traced graph, so the
    graph cache is cleared and their tuples freed), then the never-braking cage at 25/25
    m/s, gap 50 m, 100 steps, mu 0.8, intervals only. It collides at step 88 (the default
    config refutes it), so intervals must never prove it. On the id()-keyed code it came
    back proved in 4 of 5 tries."""
    intervals_only = BmcConfig(horizon_steps=100, falsify=False, paving_budget=0, use_z3=False)
    for attempt in range(3):
        for i in range(65):  # each a new graph at mu 0.1, its constants' enclosures computed
            g = bmc.trace_step(never_brake, Fraction(1, 10), VehicleParams(mass_kg=Fraction(1500 + 100 * attempt + i)))
            bmc.interval_step(g, [bmc.Interval.of(Fraction(x)) for x in (50, 25, 0, 25, 1, -6)])
        r = bmc.bmc(never_brake, TARGET, MU, config=intervals_only)
        assert r.verdict is not ProofVerdict.PROVED, f"attempt {attempt}: {r.statement}"
    assert bmc.bmc(never_brake, TARGET, MU, config=BmcConfig(horizon_steps=100)).verdict is ProofVerdict.REFUTED


def test_graph_tables_live_on_the_graph() -> None:
    """Every table derived from a graph is memoised on the graph itself: no module-level
    table keyed by ``id()`` is left in the closed-loop analysis."""
    for mod in (bmc, paving, certify, envelope):
        for name, value in vars(mod).items():
            if isinstance(value, dict) and name.startswith("_") and name.isupper():
                for key in value:
                    assert not isinstance(key, int), f"{mod.__name__}.{name} is keyed by an int (an id()?)"


def test_a_spec_built_in_code_gets_its_own_step(always_brake: specmod.CageSpec,
                                                never_brake: specmod.CageSpec) -> None:
    """``dataclasses.replace(always_brake, cages=never.cages)`` keeps always_brake's file
    hash and name; it was reported proved from always_brake's cached step. Its verdict
    must be never_brake's (refuted), cached state or not."""
    cfg = BmcConfig(horizon_steps=100)
    assert bmc.bmc(always_brake, TARGET, MU, config=cfg).verdict is not ProofVerdict.REFUTED
    mixed = dataclasses.replace(always_brake, cages=never_brake.cages)
    assert mixed.sha256 == always_brake.sha256 and mixed.name == always_brake.name
    assert mixed.content_digest == never_brake.content_digest != always_brake.content_digest
    got = bmc.bmc(mixed, TARGET, MU, config=cfg)
    bmc.clear_caches()
    fresh = bmc.bmc(mixed, TARGET, MU, config=cfg)
    assert got.verdict is fresh.verdict is ProofVerdict.REFUTED
    assert got.counterexample == fresh.counterexample
    lead = LeadBounds()
    assert bmc.query_seed(mixed, TARGET, MU, lead) == bmc.query_seed(never_brake, TARGET, MU, lead)
    assert bmc.query_seed(mixed, TARGET, MU, lead) != bmc.query_seed(always_brake, TARGET, MU, lead)
    g, p = envelope.EnvelopeGrid(), VehicleParams()
    assert envelope.envelope_digest(mixed, g, cfg, p) != envelope.envelope_digest(always_brake, g, cfg, p)


def test_content_digest_ignores_formatting_not_content(tmp_path) -> None:
    """Two files that differ only in layout, comments and names of the spec give one
    digest; one changed number gives another."""
    a = specmod.loads('name = "a"\n[[cage]]\nname = "TH"\nmetric = "time_headway"\nabove = 0\n'
                      'segments = [{ upto = 1.0, slope = -1, intercept = 1.5 }]\n')
    b = specmod.loads('# another file\nname = "b"\ndescription = "x"\n[[cage]]\nname = "TH"\n'
                      'metric = "time_headway"\nabove = 0\nsegments = [{upto="1", slope=-1, intercept="3/2"}]\n')
    c = specmod.loads('name = "a"\n[[cage]]\nname = "TH"\nmetric = "time_headway"\nabove = 0\n'
                      'segments = [{ upto = 1.0, slope = -1, intercept = 1.4 }]\n')
    assert a.sha256 != b.sha256 and a.content_digest == b.content_digest != c.content_digest


# ---------------------------------------------------------------- the exact certificate


def _standstill_cex(mu: str) -> bmc.Counterexample:
    path = REPO / "proofs" / "kuutti2021" / "envelope" / "standstill" / f"mu{mu}" / "counterexample.json"
    return bmc.Counterexample.from_json(json.loads(path.read_text(encoding="utf-8")))


@pytest.mark.parametrize("mu", ["0.4", "1"])
def test_the_standstill_creep_is_certified_in_the_exact_model(bundled: specmod.CageSpec, mu: str) -> None:
    """The README's standstill refutation: a host at rest creeps into a stopped lead.
    Float enclosures cannot decide the stop clamp at v = 0 (v + (-v / dt) dt straddles
    0, so the rolling-resistance switch does too): certified None, shown as a plain
    refutation before. The exact forms decide it: the exact model collides too."""
    cex = _standstill_cex(mu)
    g = bmc.trace_step(bundled, Fraction(cex.friction), VehicleParams())
    assert certify_by_intervals(g, cex) is None  # why the exact forms are needed
    assert bmc.certify_collision(bundled, cex) is True
    rep = bmc.replay(bundled, cex)
    assert rep.verdict is ProofVerdict.REFUTED and rep.certified is True


class _ExactPresentation(ExactOps):
    """ExactOps plus ``posinf`` for closed_loop's presentation outputs (never used here)."""

    def posinf(self) -> Fraction:
        return Fraction(10**30)


def test_exact_forms_contain_the_exact_rational_step(bundled: specmod.CageSpec, full_brake: specmod.CageSpec,
                                                     never_brake: specmod.CageSpec) -> None:
    """The exact forms over the traced graph contain the exact rational step, computed
    independently by :class:`ExactOps` over :func:`closed_loop`: 6 steps from random
    states, and from the corners v = 0 and v_lead = 0 where the clamps bite."""
    rng = np.random.default_rng(7)
    p = VehicleParams()
    ex = _ExactPresentation()
    for spec in (bundled, full_brake, never_brake):
        for mu in (Fraction(2, 5), Fraction(1)):
            g = bmc.trace_step(spec, mu, p)
            for trial in range(6):
                v = Fraction(0) if trial == 0 else Fraction(int(rng.integers(0, 3000)), 100)
                st = [Fraction(int(rng.integers(1, 8000)), 100), v, Fraction(int(rng.integers(-600, 200)), 100),
                      Fraction(0) if trial == 1 else Fraction(int(rng.integers(0, 3000)), 100)]
                forms = [certify.Form(x) for x in st]
                sym = certify._Symbols()
                for _ in range(6):
                    act = Fraction(int(rng.integers(-100, 101)), 100)
                    al = Fraction(int(rng.integers(-600, 201)), 100)
                    out = closed_loop(ex, spec, p, RewardParams(), *st, act, al, Fraction(1), mu, Fraction(1),
                                      lead=LeadParams())
                    st = [out["gap_m"], out["v_host_mps"], out["a_host_mps2"], out["v_lead_mps"]]
                    forms = certify.exact_step(g, forms, [certify.Form(act), certify.Form(al)], sym)
                    for f, x in zip(forms, st, strict=True):
                        lo, hi = f.range()
                        assert lo <= x <= hi, (spec.name, trial, f.c, x)
                    forms = [f if not f.co and f.c.denominator <= 1 << certify.PRECISION_BITS
                             else sym.box(*f.range()) for f in forms]


def test_a_refutation_names_the_model_it_is_about(never_brake: specmod.CageSpec) -> None:
    """A certified refutation says so; one certified only in float64 is labelled, never
    shown as a plain ``refuted``."""
    r = bmc.bmc(never_brake, TARGET, MU, config=BmcConfig(horizon_steps=100))
    assert r.verdict is ProofVerdict.REFUTED and r.refutation_model == "exact" and r.label == "refuted"
    float_only = dataclasses.replace(r, replay=dataclasses.replace(r.replay, certified=None))
    assert float_only.refutation_model == "float64" and float_only.label == "refuted (float64 only)"
    assert "float64 simulator only" in float_only.statement
    assert float_only.to_json()["refutation_model"] == "float64"


# ---------------------------------------------------------------- budgets in work, not seconds


class _SlowClock:
    """time.perf_counter as seen by a machine 1000x slower (or under heavy load)."""

    def __init__(self) -> None:
        self.real = time.perf_counter  # the module's own: bmc.time *is* the time module
        self.t0 = self.real()

    def __call__(self) -> float:
        return self.t0 + (self.real() - self.t0) * 1000.0


def _key(r: bmc.BmcResult) -> tuple[object, ...]:
    return r.verdict, r.method, r.proved_steps, r.counterexample, dict(r.work), r.reproducible


def test_no_verdict_depends_on_the_clock(monkeypatch: pytest.MonkeyPatch, full_brake: specmod.CageSpec,
                                         never_brake: specmod.CageSpec, bundled: specmod.CageSpec) -> None:
    """The same queries under a clock running 1000x fast (a machine 1000x slower) give the
    same verdicts, proved steps, counterexamples and work: every budget counts work. A
    proof, a refutation by z3, an unknown at the z3 budget, and the same cell refuted by the
    cross-entropy search (candidates counted)."""
    small = BmcConfig(horizon_steps=250, paving_budget=3_000, z3_rlimit=20_000, search_candidates=64, cem_rounds=0)
    grid = envelope.EnvelopeGrid()
    cell = grid.cell_params()[150]  # v 20 m/s, TH 1 s, closing 0, mu 0.6, lead -3: unknown in the envelope
    queries = [(full_brake, InitialBox.point(gap_m=60, v_host_mps=30, v_lead_mps=30), LeadBounds(Fraction(-3)),
                BmcConfig(horizon_steps=60, use_z3=False)),
               (never_brake, InitialBox.point(gap_m=2, v_host_mps=25, v_lead_mps=20), LeadBounds(),
                BmcConfig(horizon_steps=12, falsify=False, use_intervals=False, paving_budget=0, check_every=12,
                          z3_rlimit=5_000_000)),
               (bundled, grid.box(cell), LeadBounds(-cell["lead_decel_mps2"], grid.lead_a_max_mps2), small),
               (bundled, grid.box(cell), LeadBounds(-cell["lead_decel_mps2"], grid.lead_a_max_mps2),
                BmcConfig(horizon_steps=250, paving_budget=0, use_z3=False, search_candidates=64, cem_rounds=4))]
    mus = [MU, MU, cell["friction"], cell["friction"]]
    quiet = [bmc.bmc(s, b, mu, lead=lb, config=c) for (s, b, lb, c), mu in zip(queries, mus, strict=True)]
    assert [r.verdict for r in quiet] == [ProofVerdict.PROVED, ProofVerdict.REFUTED, ProofVerdict.UNKNOWN,
                                          ProofVerdict.REFUTED]
    assert quiet[3].method == "cem"
    clock = _SlowClock()
    monkeypatch.setattr(time, "perf_counter", clock)  # bmc, paving and z3work all read it
    bmc.clear_caches()
    slow = [bmc.bmc(s, b, mu, lead=lb, config=c) for (s, b, lb, c), mu in zip(queries, mus, strict=True)]
    assert [_key(r) for r in slow] == [_key(r) for r in quiet]


def test_the_wall_clock_guard_is_flagged_not_reproducible(monkeypatch: pytest.MonkeyPatch,
                                                          full_brake: specmod.CageSpec) -> None:
    """An outer guard that fires makes the answer unknown for "wall-clock guard" and not
    reproducible (here the clock jumps an hour per reading, so the guard surely fires)."""
    t0 = time.perf_counter()
    ticks = iter(range(10**9))
    clock = lambda: t0 + 3600.0 * next(ticks)  # noqa: E731
    monkeypatch.setattr(time, "perf_counter", clock)
    r = bmc.bmc(full_brake, InitialBox.point(gap_m=60, v_host_mps=30, v_lead_mps=30), MU,
                lead=LeadBounds(Fraction(-3)), config=BmcConfig(horizon_steps=250, use_z3=False, guard_s=1.0))
    assert r.verdict is ProofVerdict.UNKNOWN and "wall-clock guard" in (r.reason or "")
    assert r.reproducible is False and r.to_json()["reproducible"] is False
