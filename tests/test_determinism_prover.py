"""Prover verdicts are a function of the query and the work budget: each
obligation in its own z3 context with fixed seeds, z3's ``rlimit`` as the budget,
a wall-clock limit only as an outer guard whose answers say they are not
reproducible.

No test here asserts a verdict a slower machine could change: budgets are in
z3's resource units, and the wall-clock guard is triggered with a zero guard
(checked before solving) or a fake clock.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
import z3

from cageverify import prover
from cageverify import spec as specmod
from cageverify.prover import engine
from cageverify.prover.engine import (
    DEFAULT_GUARD_S,
    DEFAULT_RLIMIT,
    WALL_CLOCK_GUARD,
    Budgeted,
    ObligationResult,
    ProofVerdict,
    Query,
    QueryBuilder,
    classify_unknown,
    decide,
    fresh_solver,
    rlimit_count,
)
from cageverify.prover.obligations import catalogue
from tests.conftest import run_cli

ROOT = Path(__file__).resolve().parents[1]
BUNDLED = specmod.resolve(None)


def _queries() -> dict[str, Query]:
    return {q.id: q for q in catalogue(BUNDLED)}


def _key(r: ObligationResult) -> tuple[object, ...]:
    """What must not change between two decisions of one query."""
    return r.verdict, r.counterexample, r.reason, r.rlimit_count, r.reproducible


def _unrelated_z3_work() -> None:
    """Solver work in the global context: terms, checks, learnt state, a spent counter."""
    x, y, z = z3.Reals("x y z")
    for i in range(40):
        s = z3.Solver()
        s.add(x * x + y * y < i + 1, x * y * z > i / 3, z3.Or(x > z, y < -z))
        s.check()
    s = z3.Solver()
    s.set("random_seed", 7)
    for i in range(30):
        s.push()
        s.add(x + 2 * y - z == i, z3.Or(x < i, y > 2 * i), x * y > 1)
        s.check()
        s.pop()


@pytest.fixture
def foreign_global_seeds() -> Iterator[None]:
    """Someone in the process changed z3's module-wide seeds; restored afterwards."""
    old = {k: z3.get_param(k) for k in ("sat.random_seed", "smt.random_seed", "nlsat.seed")}
    for k in old:
        z3.set_param(k, 11)
    yield
    for k, v in old.items():
        z3.set_param(k, int(v))


# ---------------------------------------------------------------- (a) no history


@pytest.mark.parametrize("oid", ["TH.continuity", "arbitration.transparency", "semantics.risk_monotone"])
def test_verdict_and_work_do_not_depend_on_what_ran_before(oid: str, foreign_global_seeds: None) -> None:
    """Decide, run unrelated z3 work and other obligations in the same process
    (with foreign global seeds), decide again: the same verdict, counterexample and
    resource count, the count within the budget."""
    queries = _queries()
    first = decide(queries[oid])
    _unrelated_z3_work()
    for other in ("TH.monotone", "arbitration.minimality", "TTC.range"):
        decide(queries[other])
    again = decide(_queries()[oid])  # rebuilt: new terms in a global context that has moved on
    assert _key(again) == _key(first)
    assert first.rlimit == DEFAULT_RLIMIT and first.rlimit_count is not None
    assert 0 < first.rlimit_count <= DEFAULT_RLIMIT and first.reproducible


def test_counts_in_this_process_match_a_fresh_process() -> None:
    """The whole bundled table after unrelated work here equals a fresh interpreter's."""
    _unrelated_z3_work()
    here = {r.id: (r.verdict.value, r.rlimit_count) for r in prover.prove(BUNDLED).results}
    code = ("import json; from cageverify import prover, spec; "
            "print(json.dumps({r.id: [r.verdict.value, r.rlimit_count] "
            "for r in prover.prove(spec.resolve(None)).results}))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                          timeout=600, check=True)
    fresh = {k: tuple(v) for k, v in json.loads(proc.stdout).items()}
    assert here == fresh


def test_default_budget_leaves_a_wide_margin_on_the_bundled_spec() -> None:
    """Every bundled obligation uses under 1/20 of the default budget (the margin
    DEFAULT_RLIMIT's comment promises), and the table is README's."""
    report = prover.prove(BUNDLED)
    assert report.counts() == {"proved": 14, "refuted": 1, "unknown": 0, "error": 0}
    assert all(r.rlimit_count is not None and 20 * r.rlimit_count <= DEFAULT_RLIMIT for r in report.results)


# ---------------------------------------------------------------- (b) the budget


def test_a_tiny_budget_is_unknown_naming_the_resource_limit_and_reproducible() -> None:
    """rlimit 100 on a query that needs far more: unknown, the same twice (count
    included), flagged reproducible."""
    q = _queries()["semantics.risk_monotone"]
    runs = [decide(q, rlimit=100) for _ in range(2)]
    for r in runs:
        assert r.verdict is ProofVerdict.UNKNOWN
        assert r.reason is not None and "work budget" in r.reason and "rlimit 100" in r.reason
        assert r.reproducible and r.rlimit == 100
        assert r.to_json()["budget"] == {"rlimit": 100} and r.to_json()["reproducible"] is True
    assert _key(runs[0]) == _key(runs[1])


def _two_checks(budget: int) -> tuple[z3.CheckSatResult, z3.CheckSatResult, int, int, str | None]:
    """Two checks on one Budgeted solver of a fresh context, as decide() runs them."""
    ctx = z3.Context()
    x, y, z = z3.Reals("x y z", ctx)
    s = fresh_solver(ctx)
    run = Budgeted(s, budget, DEFAULT_GUARD_S)
    s.add(x * x * y + y * y * x > 1, x + y < 3, x * y > 1)
    first = run.check()
    after_first = run.used
    run.arm()
    s.push()
    s.add(x * y * z > 2, z * z * x + y < 1, x + y + z > 4)
    return first, run.check(), after_first, run.used, run.why


def test_the_budget_is_shared_by_both_check_sats() -> None:
    """A budget above what either check needs alone but below both together: the
    first check is decided, the second gets only the rest and is unknown by the
    budget (with a per-check budget it would have been decided)."""
    first, second, c1, total, _ = _two_checks(10**9)
    assert (first, second) == (z3.sat, z3.unsat)
    budget = max(c1, total - c1) + min(c1, total - c1) // 2
    runs = [_two_checks(budget) for _ in range(2)]
    assert runs[0] == runs[1]
    first, second, used1, _, why = runs[0]
    assert first == z3.sat and used1 == c1
    assert second == z3.unknown and why == f"z3 work budget exhausted (rlimit {budget} resource units)"


def test_z3_rlimit_is_per_check_while_its_count_is_per_context() -> None:
    """What the engine's Budgeted relies on (z3 issue #6022): one rlimit set on a
    solver bounds each check afresh, so checks may together spend more than it,
    and the 'rlimit count' statistic accumulates over the context."""
    ctx = z3.Context()
    x, y = z3.Reals("x y", ctx)
    s = fresh_solver(ctx)
    one = z3.Context()
    probe = fresh_solver(one)
    a, b = z3.Reals("x y", one)
    probe.add(a * a * b + b * b * a > 1, a + b < 3, a * b > 1)
    assert probe.check() == z3.sat
    cost = rlimit_count(probe)
    s.set("rlimit", 3 * cost)
    counts = []
    for i in range(12):
        s.push()
        s.add(x * x * y + y * y * x > 1 + i, x + y < 3 + i, x * y > 1)
        s.check()  # some may be unknown; the point is the counter
        s.pop()
        counts.append(rlimit_count(s))
    assert counts == sorted(counts) and counts[-1] > 3 * cost  # cumulative, past one check's limit


def test_invalid_budgets_are_rejected() -> None:
    q = _queries()["TH.range"]
    for bad in (0, -5, True, 1.5):
        with pytest.raises(ValueError, match="rlimit"):
            decide(q, rlimit=bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="guard"):
        decide(q, guard_s=-1)


# ---------------------------------------------------------------- (c) the guard


def test_a_zero_guard_gives_wall_clock_guard_not_reproducible() -> None:
    """A guard of 0 s is checked before z3 runs, so this cannot race the machine."""
    r = decide(_queries()["TH.range"], guard_s=0)
    assert r.verdict is ProofVerdict.UNKNOWN and r.reason == WALL_CLOCK_GUARD
    assert r.reproducible is False and r.to_json()["reproducible"] is False
    report = prover.prove(BUNDLED, guard_s=0, only=lambda oid: oid.startswith("TH."))
    assert not report.reproducible
    doc = report.to_json()
    assert doc["budget"] == {"rlimit": DEFAULT_RLIMIT}
    assert doc["summary"]["reproducible"] is False
    assert all(e["reproducible"] is False and e["reason"] == WALL_CLOCK_GUARD for e in doc["results"])


def test_guard_running_out_between_the_two_checks(monkeypatch: pytest.MonkeyPatch) -> None:
    """A fake clock that moves 60 s per reading under a 100 s guard: the premises
    are checked, the refutation is not: unknown by the guard, not reproducible."""
    clock = iter(range(0, 10**6, 60))
    monkeypatch.setattr(engine.time, "monotonic", lambda: float(next(clock)))
    r = decide(_queries()["TH.range"], guard_s=100)
    assert r.verdict is ProofVerdict.UNKNOWN and r.reason == WALL_CLOCK_GUARD and not r.reproducible


@pytest.mark.parametrize(("args", "reason", "reproducible"), [
    (("canceled", 500, 500, False), "z3 work budget exhausted (rlimit 500 resource units)", True),
    (("canceled", 900, 500, True), "z3 work budget exhausted (rlimit 500 resource units)", True),
    (("canceled", 10, 500, False), WALL_CLOCK_GUARD, False),
    (("timeout", 10, 500, False), WALL_CLOCK_GUARD, False),
    (("(incomplete (theory arithmetic))", 10, 500, True), WALL_CLOCK_GUARD, False),
    (("(incomplete (theory arithmetic))", 10, 500, False),
     "z3 says unknown ((incomplete (theory arithmetic)))", True),
], ids=["budget", "budget-over-deadline", "timer", "timeout", "past-deadline", "z3-gives-up"])
def test_classify_unknown(args: tuple[str, int, int, bool], reason: str, reproducible: bool) -> None:
    """The work counter decides first (deterministic); a timer's cancel is the guard."""
    assert classify_unknown(*args) == (reason, reproducible)


# ---------------------------------------------------------------- text, ledger, CLI


def _tiny_query() -> Query:
    qb = QueryBuilder()
    x = qb.real("x")
    return Query("t", "t", qb, [x >= 0], x + 1 > 0, dict(qb.decls), lambda cex: None)


def test_terms_from_any_context_are_decided_in_a_fresh_one() -> None:
    """decide() leaves the caller's terms alone and z3's global counter unmoved."""
    q = _tiny_query()
    ctx_before = q.premises[0].ctx
    r = decide(q)
    assert r.verdict is ProofVerdict.PROVED and q.premises[0].ctx is ctx_before
    assert decide(q).rlimit_count == r.rlimit_count


def test_check_ledger_counts_are_reproducible(tmp_path: Path) -> None:
    """The ledger's SMT-LIB text, re-decided by z3 twice: the same answers and counts."""
    report = prover.prove(BUNDLED, only=lambda oid: oid.startswith("TH."))
    prover.write_ledger(report, BUNDLED, tmp_path)
    doc = json.loads((tmp_path / "ledger.json").read_text())
    assert doc["budget"] == {"rlimit": DEFAULT_RLIMIT}
    assert all(e["reproducible"] is True and e["rlimit_count"] > 0 for e in doc["results"])
    runs = [prover.check_ledger(tmp_path, solvers=("z3",)) for _ in range(2)]
    assert [(c.id, c.ok, c.rlimit_count) for c in runs[0]] == [(c.id, c.ok, c.rlimit_count) for c in runs[1]]
    assert all(c.ok and c.reproducible and c.rlimit_count for c in runs[0])
    tight = prover.check_ledger(tmp_path, solvers=("z3",), rlimit=10)
    assert all(not c.ok and c.reproducible for c in tight)
    assert all(any("work budget" in p for p in c.problems) for c in tight)


def test_cvc5_budget_is_work_too(tmp_path: Path) -> None:
    """cvc5 with a tiny resource budget answers unknown (RESOURCEOUT), not a wrong answer."""
    report = prover.prove(BUNDLED, only=lambda oid: oid == "semantics.risk_monotone")
    prover.write_ledger(report, BUNDLED, tmp_path)
    (check,) = prover.check_ledger(tmp_path, solvers=("cvc5",), cvc5_rlimit=50)
    assert not check.ok and any("RESOURCEOUT" in p for p in check.problems), check.problems


def test_cli_defaults_match_the_engine() -> None:
    """The CLI spells the defaults out (it imports z3 lazily); they must not drift."""
    from cageverify.cli import common

    assert (common.DEFAULT_RLIMIT, common.DEFAULT_GUARD_S) == (DEFAULT_RLIMIT, DEFAULT_GUARD_S)
    assert engine.DEFAULT_CVC5_RLIMIT == 1_000_000  # check-ledger's --cvc5-rlimit default


def test_cli_prove_rlimit_and_guard_in_json() -> None:
    """`prove --rlimit 20 --json`: every obligation unknown by the budget (exit 3),
    reproducible, the budget in the document; `--timeout` is still accepted."""
    proc = run_cli("prove", "--rlimit", "20", "--timeout", "600", "--json")
    assert proc.returncode == 3, proc.stderr
    doc = json.loads(proc.stdout)
    assert doc["budget"] == {"rlimit": 20} and doc["summary"]["reproducible"] is True
    assert {e["verdict"] for e in doc["results"]} == {"unknown"}
    assert all(e["reproducible"] and "work budget" in e["reason"] for e in doc["results"])
    assert run_cli("prove", "--rlimit", "0").returncode == 2


def test_cli_check_ledger_rlimit() -> None:
    """`check-ledger --rlimit 10`: z3 cannot re-decide, so the check fails (exit 1),
    reproducibly, and the JSON says with what budget."""
    proc = run_cli("check-ledger", ROOT / "proofs" / "kuutti2021", "--rlimit", "10", "--cvc5-rlimit", "10",
                   "--json")
    assert proc.returncode == 1, proc.stderr
    rows = json.loads(proc.stdout)
    assert rows and all(r["budget"] == {"rlimit": 10, "cvc5_rlimit": 10} and r["reproducible"] for r in rows)
    assert not any(r["ok"] for r in rows)
