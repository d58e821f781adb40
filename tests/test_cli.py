"""The command line end to end, as a subprocess: `cageverify prove` (table, --json,
--smtlib, --cross-check, --ledger) and `cageverify plot`."""

from __future__ import annotations

import hashlib
import json
from fractions import Fraction
from pathlib import Path
from typing import Any

import pytest

from cageverify import spec as specmod
from cageverify.prover.engine import DEFAULT_RLIMIT, cross_check
from cageverify.prover.obligations import catalogue
from tests.conftest import BROKEN_DIR, BUNDLED_SPEC, CLEAN_SPEC, run_cli, write_spec

BUNDLED_IDS = [q.id for q in catalogue(specmod.load(BUNDLED_SPEC))]


def flat(text: str) -> str:
    """Text with every run of whitespace made one space (rich wraps at 80 columns)."""
    return " ".join(text.split())


def prove_json(*args: str | Path) -> tuple[int, dict[str, Any]]:
    """`cageverify prove ... --json`: exit code and the parsed document (stdout
    must be nothing but the JSON)."""
    proc = run_cli("prove", *args, "--json")
    assert "Traceback" not in proc.stderr
    return proc.returncode, json.loads(proc.stdout)


@pytest.fixture(scope="module")
def bundled_json() -> tuple[int, dict[str, Any]]:
    return prove_json()


# ---------------------------------------------------------------- prove


def test_prove_bundled_exits_1_and_names_the_finding() -> None:
    """The paper's cages: exit code 1, the TH jump reported with its counterexample."""
    proc = run_cli("prove")
    assert proc.returncode == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    text = flat(proc.stdout)
    assert "TH.continuity" in text
    assert "finding: TH.continuity refuted" in text
    assert "counterexample: TH.metric=8/5, left=1/5, right=0" in text
    assert "14 proved, 1 refuted, 0 unknown, 0 internal errors" in text


def test_prove_bundled_by_name_same_as_default(bundled_json: tuple[int, dict[str, Any]]) -> None:
    """`prove kuutti2021` is the default spec (paths: see test_json_sha256_of_a_user_file)."""
    code, doc = prove_json("kuutti2021")
    assert code == 1
    assert doc["spec"] == bundled_json[1]["spec"]


def test_prove_clean_exits_0() -> None:
    """The continuous clean spec proves everything: exit code 0."""
    proc = run_cli("prove", CLEAN_SPEC)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "15 proved, 0 refuted" in flat(proc.stdout)
    assert "finding:" not in proc.stdout


def test_json_schema(bundled_json: tuple[int, dict[str, Any]]) -> None:
    """--json: spec {name, sha256}, one result per obligation in catalogue order,
    each with id, description, verdict, counterexample, reason, seconds, the work
    budget, the work used and whether it is reproducible; a summary that adds up."""
    code, doc = bundled_json
    assert code == 1
    assert set(doc) == {"spec", "budget", "results", "summary"}
    assert doc["budget"] == {"rlimit": DEFAULT_RLIMIT}
    assert doc["spec"] == {"name": "kuutti2021",
                           "sha256": hashlib.sha256(BUNDLED_SPEC.read_bytes()).hexdigest()}
    assert [r["id"] for r in doc["results"]] == BUNDLED_IDS
    for r in doc["results"]:
        assert {"id", "description", "verdict", "counterexample", "reason", "seconds"} <= set(r)
        assert r["verdict"] in {"proved", "refuted", "unknown", "error"}
        assert isinstance(r["seconds"], int | float) and r["seconds"] >= 0
        assert isinstance(r["description"], str) and r["description"]
        assert (r["counterexample"] is None) == (r["verdict"] == "proved")
        assert "cross_check" not in r
        assert r["budget"] == doc["budget"] and r["reproducible"] is True
        assert isinstance(r["rlimit_count"], int) and 0 < r["rlimit_count"] <= DEFAULT_RLIMIT
    s = doc["summary"]
    assert s["total"] == len(doc["results"]) == 15
    assert (s["proved"], s["refuted"], s["unknown"], s["error"]) == (14, 1, 0, 0)
    assert s["seconds"] >= 0
    assert s["reproducible"] is True and s["rlimit_count"] == sum(r["rlimit_count"] for r in doc["results"])


def test_json_counterexample_is_exact_text(bundled_json: tuple[int, dict[str, Any]]) -> None:
    """The counterexample values are exact rationals as text."""
    (th,) = [r for r in bundled_json[1]["results"] if r["id"] == "TH.continuity"]
    assert th["verdict"] == "refuted"
    assert th["counterexample"] == {"TH.metric": "8/5", "left": "1/5", "right": "0"}
    assert Fraction(th["counterexample"]["TH.metric"]) == Fraction(8, 5)


def test_json_sha256_of_a_user_file(tmp_path: Path) -> None:
    """A spec given by path; the digest in --json is the file's sha256 (what
    `sha256sum` prints). A broken spec exits 1."""
    raw = (BROKEN_DIR / "jump.toml").read_bytes() + b"\n# a comment changes the digest\n"
    path = write_spec(tmp_path, raw)
    code, doc = prove_json(path)
    assert code == 1
    assert doc["spec"] == {"name": "jump", "sha256": hashlib.sha256(raw).hexdigest()}
    assert [r["id"] for r in doc["results"] if r["verdict"] == "refuted"] == ["TTC.continuity"]


def test_smtlib_dir(tmp_path: Path) -> None:
    """--smtlib DIR writes one .smt2 per obligation, each with two (check-sat),
    and cvc5 re-decides each file to the verdict z3 reported."""
    out = tmp_path / "smt"
    code, doc = prove_json("--smtlib", out)
    assert code == 1
    files = sorted(out.glob("*.smt2"))
    assert sorted(p.stem for p in files) == sorted(BUNDLED_IDS)
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in files)  # nothing else
    verdicts = {r["id"]: r["verdict"] for r in doc["results"]}
    expected = {"proved": ("sat", "unsat"), "refuted": ("sat", "sat")}
    for p in files:
        text = p.read_text()
        assert text.count("(check-sat)") == 2, p.name
        assert f"; obligation: {p.stem}" in text
        assert "kuutti2021" in text
        assert cross_check(text, p.name) == expected[verdicts[p.stem]], p.name


@pytest.mark.parametrize(("spec", "code"), [(None, 1), (CLEAN_SPEC, 0)], ids=["bundled", "clean"])
def test_cross_check_agrees_everywhere(spec: Path | None, code: int) -> None:
    """--cross-check: cvc5 is run on every obligation and agrees with z3."""
    args = ([spec] if spec else []) + ["--cross-check"]
    got_code, doc = prove_json(*args)
    assert got_code == code
    assert len(doc["results"]) == 15
    for r in doc["results"]:
        assert "cross_check" in r, r["id"]
        assert "agrees" in r["cross_check"], (r["id"], r["cross_check"])
        assert r["verdict"] in {"proved", "refuted"}


def test_ledger(tmp_path: Path) -> None:
    """--ledger DIR writes ledger.json (no timings, no cross-check notes) and the
    SMT-LIB file of every obligation, each tied to its entry by sha256. (With
    --cross-check and no --json, the table also gets a cvc5 column.)"""
    d = tmp_path / "ledger"
    proc = run_cli("prove", "--ledger", d, "--cross-check")
    assert proc.returncode == 1, proc.stderr
    assert "cvc5" in proc.stdout and "agrees" in proc.stdout
    doc = json.loads((d / "ledger.json").read_text())
    assert doc["spec"]["name"] == "kuutti2021"
    assert "seconds" not in doc["summary"]
    assert set(doc["tool"]) == {"cageverify", "z3"}
    assert [e["id"] for e in doc["results"]] == BUNDLED_IDS
    for e in doc["results"]:
        assert "seconds" not in e and "cross_check" not in e
        text = (d / e["smtlib"]).read_bytes()
        assert hashlib.sha256(text).hexdigest() == e["smtlib_sha256"]
        assert text.count(b"(check-sat)") == 2
    # deterministic: a second run writes the same ledger
    d2 = tmp_path / "again"
    assert run_cli("prove", "--ledger", d2).returncode == 1
    assert (d2 / "ledger.json").read_text() == (d / "ledger.json").read_text()


# ---------------------------------------------------------------- plot


PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_plot_png(tmp_path: Path) -> None:
    """`plot -o x.png` writes a non-empty PNG and reports the TH jump."""
    out = tmp_path / "x.png"
    proc = run_cli("plot", "-o", out, "--json")
    assert proc.returncode == 0, proc.stderr
    assert out.stat().st_size > 1000
    assert out.read_bytes()[:8] == PNG_MAGIC
    doc = json.loads(proc.stdout)
    assert doc["output"] == str(out)
    assert doc["jumps"] == [{"cage": "TH", "at": "8/5", "left": "1/5", "right": "0"}]


def test_plot_clean_has_no_jumps_and_svg(tmp_path: Path) -> None:
    """The clean spec has no jumps to mark; .svg output is SVG text."""
    out = tmp_path / "sub" / "clean.svg"
    proc = run_cli("plot", CLEAN_SPEC, "-o", out, "--json")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["jumps"] == []
    assert b"<svg" in out.read_bytes()[:2000]


def test_plot_text_output(tmp_path: Path) -> None:
    """Without --json, plot says what it marked and where it wrote."""
    out = tmp_path / "p.png"
    proc = run_cli("plot", "kuutti2021", "-o", out)
    assert proc.returncode == 0
    assert "TH: jump at 8/5, from 1/5 (left) to 0 (right)" in flat(proc.stdout)
    assert f"wrote{out}" in "".join(proc.stdout.split())  # rich may fold a long path


# ---------------------------------------------------------------- found bugs


def test_cross_check_with_a_spaced_cage_name(tmp_path: Path) -> None:
    """A cage name is any non-empty string, e.g. "TH cage"; cross-checking its
    spec must still agree everywhere.

    BUG: engine.to_smtlib writes ``(declare-fun TH cage.metric () Real)``
    without SMT-LIB |quoting|, so cvc5 cannot parse the per-cage queries:
    cross_check reports "cvc5 failed: Expected a LPAREN_TOK ..." and the
    --smtlib files of those obligations are not valid SMT-LIB.
    """
    text = CLEAN_SPEC.read_text().replace('name = "TH"', 'name = "TH cage"')
    path = write_spec(tmp_path, text)
    code, doc = prove_json(path, "--cross-check")
    assert code == 0
    bad = {r["id"]: r["cross_check"] for r in doc["results"] if "agrees" not in r.get("cross_check", "")}
    assert not bad
