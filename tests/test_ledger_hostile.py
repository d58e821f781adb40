"""A verdict ledger is written as a whole or not at all, and read back as untrusted input.

`prove --ledger` killed midway used to leave the old ledger.json beside new .smt2 files
(check-ledger then reported a mismatch per file); a ledger from someone else could name
an absolute ``smtlib`` path (read outside the ledger), bad types (a traceback) or a
malformed script (a traceback from the solver's parser).
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

import pytest

from cageverify import prover, spec
from cageverify.errors import InputError
from cageverify.prover import PENDING, check_ledger, recover_ledger, write_ledger
from tests.conftest import REPO, run_cli, stderr_lines

TOY = REPO / "tests" / "specs" / "toy" / "always_brake.toml"


@pytest.fixture(scope="module")
def reports() -> dict[str, tuple[prover.ProofReport, spec.CageSpec]]:
    out = {}
    for key, src in (("paper", None), ("toy", str(TOY))):
        cages = spec.resolve(src)
        out[key] = (prover.strip_cross_check(prover.prove(cages)), cages)
    return out


def _ok(directory: Path) -> bool:
    return all(c.ok for c in check_ledger(directory, solvers=("z3",)))


def _ids(directory: Path) -> set[str]:
    return {p.stem for p in (directory / "smtlib").glob("*.smt2")}


def test_a_write_killed_while_the_new_ledger_is_assembled_leaves_the_old_one_whole(
        reports: dict, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    write_ledger(*reports["paper"], tmp_path)
    before = (tmp_path / "ledger.json").read_bytes()
    real = prover.ledger.atomic_write_text
    calls = {"n": 0}

    def dies_on_the_third(path: Path | str, text: str) -> None:
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt  # as a kill would, halfway through the files
        real(path, text)

    monkeypatch.setattr(prover.ledger, "atomic_write_text", dies_on_the_third)
    with pytest.raises(KeyboardInterrupt):
        write_ledger(*reports["toy"], tmp_path)
    monkeypatch.setattr(prover.ledger, "atomic_write_text", real)
    assert (tmp_path / "ledger.json").read_bytes() == before
    recover_ledger(tmp_path)  # an incomplete pending ledger is dropped
    assert not (tmp_path / PENDING).exists()
    assert (tmp_path / "ledger.json").read_bytes() == before
    assert _ok(tmp_path)


def test_a_write_killed_while_it_swaps_is_completed_by_the_next_one(
        reports: dict, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    write_ledger(*reports["paper"], tmp_path)
    real = os.replace
    calls = {"n": 0}

    def dies_after_the_smtlib_swap(src: str | Path, dst: str | Path) -> None:
        real(src, dst)
        if Path(dst).name == "smtlib":
            calls["n"] += 1
            raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", dies_after_the_smtlib_swap)
    with pytest.raises(KeyboardInterrupt):
        write_ledger(*reports["toy"], tmp_path)
    monkeypatch.setattr(os, "replace", real)
    assert calls["n"] == 1
    with pytest.raises(InputError, match="interrupted"):  # never a silent mixture
        check_ledger(tmp_path, solvers=("z3",))
    recover_ledger(tmp_path)
    doc = json.loads((tmp_path / "ledger.json").read_text())
    assert doc["spec"]["sha256"] == reports["toy"][1].sha256
    assert _ids(tmp_path) == {r.id for r in reports["toy"][0].results}
    assert _ok(tmp_path)


def _ledger(tmp_path: Path, reports: dict) -> Path:
    d = tmp_path / "ledger"
    write_ledger(*reports["toy"], d)
    return d


def _edit(d: Path, fn) -> None:  # type: ignore[no-untyped-def]
    doc = json.loads((d / "ledger.json").read_text())
    fn(doc)
    (d / "ledger.json").write_text(json.dumps(doc))


def test_an_absolute_smtlib_path_is_refused_not_read(reports: dict, tmp_path: Path) -> None:
    d = _ledger(tmp_path, reports)
    outside = tmp_path / "outside.smt2"
    shutil.copy(next((d / "smtlib").glob("*.smt2")), outside)
    _edit(d, lambda doc: doc["results"][0].update(smtlib=str(outside)))
    with pytest.raises(InputError) as info:
        check_ledger(d, solvers=("z3",))
    assert info.value.field == "results[0].smtlib" and "inside the ledger" in info.value.problem
    _edit(d, lambda doc: doc["results"][0].update(smtlib="../outside.smt2"))
    with pytest.raises(InputError, match="inside the ledger"):
        check_ledger(d, solvers=("z3",))
    (d / "smtlib" / "link.smt2").symlink_to(outside)
    _edit(d, lambda doc: doc["results"][0].update(smtlib="smtlib/link.smt2"))
    with pytest.raises(InputError, match="out of the ledger"):
        check_ledger(d, solvers=("z3",))


@pytest.mark.parametrize(("edit", "field"), [
    (lambda doc: doc["results"][0].update(verdict=["proved"]), "results[0].verdict"),
    (lambda doc: doc["results"][0].update(id=7), "results[0].id"),
    (lambda doc: doc["results"][0].pop("smtlib_sha256"), "results[0].smtlib_sha256"),
    (lambda doc: doc.update(results={"a": 1}), "results"),
    (lambda doc: doc["results"].__setitem__(0, "x"), "results[0]"),
])
def test_bad_types_in_a_ledger_are_named(reports: dict, tmp_path: Path, edit, field: str) -> None:  # type: ignore[no-untyped-def]
    d = _ledger(tmp_path, reports)
    _edit(d, edit)
    with pytest.raises(InputError) as info:
        check_ledger(d, solvers=("z3",))
    assert info.value.field == field


@pytest.mark.parametrize("text", ["(check-sat", "(assert (> x 1))(check-sat)(check-sat)",
                                  "(set-logic QF_LRA)" + "(not " * 5000 + "true" + ")" * 5000,
                                  "(set-logic QF_LRA)(assert (> x 1))(check-sat)(check-sat)"])
def test_a_malformed_smtlib_file_is_a_problem_of_its_entry_not_a_traceback(
        reports: dict, tmp_path: Path, text: str) -> None:
    d = _ledger(tmp_path, reports)
    f = next(iter(sorted((d / "smtlib").glob("*.smt2"))))
    f.write_text(text)
    import hashlib

    _edit(d, lambda doc: [e.update(smtlib_sha256=hashlib.sha256(text.encode()).hexdigest())
                          for e in doc["results"] if e["smtlib"] == f"smtlib/{f.name}"])
    checks = {c.id: c for c in check_ledger(d)}
    bad = checks[f.stem]
    assert not bad.ok and bad.problems
    assert all(c.ok for oid, c in checks.items() if oid != f.stem)


def test_cli_check_ledger_on_hostile_ledgers_is_one_line_and_exit_2(reports: dict, tmp_path: Path) -> None:
    d = _ledger(tmp_path, reports)
    _edit(d, lambda doc: doc["results"][0].update(smtlib="/etc/passwd"))
    proc = run_cli("check-ledger", d)
    assert proc.returncode == 2, proc.stderr
    lines = stderr_lines(proc)
    assert len(lines) == 1 and "ledger.json" in lines[0] and "results[0].smtlib" in lines[0], lines
    (d / "ledger.json").unlink()
    os.mkfifo(d / "ledger.json")
    t = time.perf_counter()
    proc = run_cli("check-ledger", d, timeout_s=60)
    assert time.perf_counter() - t < 30
    assert proc.returncode == 2 and "not a regular file" in proc.stderr, proc.stderr
