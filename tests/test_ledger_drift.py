"""The committed proof artefacts of the bundled spec match what the prover produces now."""

from __future__ import annotations

import json
from pathlib import Path

import z3

from cageverify import prover, spec
from cageverify.prover import check_ledger, write_ledger

LEDGER = Path(__file__).resolve().parents[1] / "proofs" / "kuutti2021"


def test_ledger_regenerates_without_drift(tmp_path: Path) -> None:
    """Regenerate ledger and SMT-LIB files; any difference is drift (run `make ledger`)."""
    cages = spec.resolve(None)
    write_ledger(prover.prove(cages), cages, tmp_path)
    committed = json.loads((LEDGER / "ledger.json").read_text())
    fresh = json.loads((tmp_path / "ledger.json").read_text())
    assert fresh["spec"] == committed["spec"]
    assert [r["id"] for r in fresh["results"]] == [r["id"] for r in committed["results"]]
    for new, old in zip(fresh["results"], committed["results"], strict=True):
        assert new["verdict"] == old["verdict"], new["id"]
        assert new["smtlib_sha256"] == old["smtlib_sha256"], f"{new['id']}: SMT-LIB query drifted"
        if committed["tool"]["z3"] == z3.get_version_string():
            # another z3 version may pick another model: compare witnesses only on the same one
            assert new["counterexample"] == old["counterexample"], new["id"]
            # ... and spend other work; on the same one, each obligation's fresh context
            # makes the resource count a function of the query (cageverify.prover.engine)
            assert (new["budget"], new["rlimit_count"]) == (old["budget"], old["rlimit_count"]), new["id"]
    for f in sorted((tmp_path / "smtlib").glob("*.smt2")):
        assert f.read_text() == (LEDGER / "smtlib" / f.name).read_text(), f.name
    assert sorted(p.name for p in (LEDGER / "smtlib").glob("*.smt2")) == \
        sorted(p.name for p in (tmp_path / "smtlib").glob("*.smt2"))


def test_committed_ledger_rechecks_with_both_solvers() -> None:
    """Each committed SMT-LIB file, parsed by z3 and by cvc5, gives its recorded verdict."""
    checks = check_ledger(LEDGER)
    assert len(checks) == 15
    bad = [(c.id, c.problems) for c in checks if not c.ok]
    assert not bad


def test_ledger_check_catches_a_tampered_file(tmp_path: Path) -> None:
    """Editing a committed query (here: weakening the refuted one) is detected."""
    cages = spec.resolve(None)
    write_ledger(prover.prove(cages), cages, tmp_path)
    f = tmp_path / "smtlib" / "TH.continuity.smt2"
    f.write_text(f.read_text().replace("(assert (>= TH.metric 0.0))", "(assert (< TH.metric 0.0))"))
    checks = {c.id: c for c in check_ledger(tmp_path)}
    assert not checks["TH.continuity"].ok
    assert any("SHA-256" in p for p in checks["TH.continuity"].problems)
    assert all(c.ok for oid, c in checks.items() if oid != "TH.continuity")
