"""`cageverify report build|check|recheck` and `cageverify record`, through a throwaway
Typer app that mounts them as cageverify.cli does."""

from __future__ import annotations

import dataclasses
import json
import shutil
import sys
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner, Result

from cageverify import evidence as ev
from cageverify.cli.report import record, report_app

EXTRA = {"allow_extra_args": True, "ignore_unknown_options": True}


def make_app(context_settings: dict[str, bool] | None = None) -> typer.Typer:
    app = typer.Typer()
    app.add_typer(report_app, name="report")
    if context_settings is None:
        app.command("record")(record)
    else:
        app.command("record", context_settings=context_settings)(record)
    return app


def invoke(*args: str, app: typer.Typer | None = None) -> Result:
    return CliRunner().invoke(app or make_app(), list(args))


def err_lines(res: Result) -> list[str]:
    return [line for line in res.stderr.splitlines() if line.strip()]


def py(code: str) -> list[str]:
    return [sys.executable, "-c", code]


@pytest.fixture
def root(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.chdir(tmp_path)
    return tmp_path


# ------------------------------------------------------------------ record


@pytest.mark.parametrize("settings", [None, EXTRA], ids=["plain", "extra-args"])
@pytest.mark.parametrize(("code", "verdict", "exit_code"), [
    (0, ev.Verdict.PASS, 0), (1, ev.Verdict.FAIL, 1), (5, ev.Verdict.INCONCLUSIVE, 3),
    (2, ev.Verdict.INCONCLUSIVE, 3)])
def test_record_maps_the_exit_code_to_a_verdict(root: Path, settings: dict[str, bool] | None, code: int,
                                                verdict: ev.Verdict, exit_code: int) -> None:
    res = invoke("record", "--id", "EV-suite", "--kind", "property_tests", "--evidence", "ev", "--",
                 *py(f"raise SystemExit({code})"), app=make_app(settings))
    assert res.exit_code == exit_code, res.output
    rec = ev.load(root / "ev" / "EV-suite.json")
    assert rec.kind is ev.Kind.PROPERTY_TESTS and rec.verdict is verdict
    assert rec.figures["exit_code"] == code
    assert err_lines(res) == [f"wrote ev/EV-suite.json: verdict {verdict.value} (exit {code})"]


def test_record_without_the_separator_works_when_extra_args_are_allowed(root: Path) -> None:
    res = invoke("record", "--id", "EV-suite", "--kind", "tests", "--evidence", "ev",
                 *py("import sys; sys.exit(1)"), app=make_app(EXTRA))
    assert res.exit_code == 1, res.output
    rec = ev.load(root / "ev" / "EV-suite.json")
    assert rec.run.command[-3:] == tuple(py("import sys; sys.exit(1)"))


def test_record_fingerprints_what_it_is_about_and_what_the_command_made(root: Path) -> None:
    (root / "src.py").write_text("x = 1\n")
    write = "open('out.txt', 'w').write('made'); open('figs.json', 'w').write('{\"killed\": 9, \"score\": 0.9}')"
    res = invoke("record", "--id", "EV-mutation", "--kind", "mutation", "--about", "code=src.py",
                 "--artefact", "out.txt", "--figures", "figs.json", "--evidence", "ev", "--title", "mutants",
                 "--", "python", "-c", write)
    assert res.exit_code == 0, res.output
    rec = ev.load(root / "ev" / "EV-mutation.json")
    assert rec.title == "mutants"
    assert {r: (fp.path, fp.sha256) for r, fp in rec.about.items()} == {
        "code": ("src.py", ev.sha256_file(root / "src.py"))}
    assert [a.path for a in rec.artefacts] == ["out.txt", "figs.json"]
    assert rec.figures["killed"] == 9 and rec.figures["score"] == 0.9
    assert rec.run.command == ("cageverify", "record", "--id", "EV-mutation", "--kind", "mutation",
                               "--about", "code=src.py", "--artefact", "out.txt", "--evidence", "ev",
                               "--title", "mutants", "--figures", "figs.json", "--", "python", "-c", write)
    assert rec.recheck == rec.run.command
    assert ev.status(rec, root).state is ev.State.SUPPORTED
    (root / "src.py").write_text("x = 2\n")
    assert ev.status(rec, root).state is ev.State.STALE


@pytest.mark.parametrize(("args", "message"), [
    (["--about", "nonsense"], "--about: 'nonsense' is not ROLE=PATH"),
    (["--about", "code=missing.py"], "missing.py: --about code: does not exist"),
    (["--kind", "sorcery"], "kind: unknown kind 'sorcery'"),
    (["--id", "EVX"], "id: 'EVX' is not an evidence id"),
])
def test_record_refuses_bad_options_in_one_line_before_running(root: Path, args: list[str], message: str) -> None:
    opts = {"--id": "EV-x", "--kind": "tests"}
    extra: list[str] = []
    for k, v in zip(args[::2], args[1::2], strict=True):
        if k in opts:
            opts[k] = v
        else:
            extra += [k, v]
    res = invoke("record", *[x for kv in opts.items() for x in kv], *extra, "--evidence", "ev", "--",
                 *py("open('ran', 'w')"))
    assert res.exit_code == 2, res.output
    lines = err_lines(res)
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], lines
    assert not (root / "ran").exists() and not (root / "ev").exists()


def test_record_refuses_paths_outside_the_root(root: Path, tmp_path_factory: pytest.TempPathFactory) -> None:
    outside = tmp_path_factory.mktemp("outside") / "f.txt"
    outside.write_text("x")
    res = invoke("record", "--id", "EV-x", "--kind", "tests", "--about", f"f={outside}", "--", *py("pass"))
    assert res.exit_code == 2
    (line,) = err_lines(res)
    assert line.startswith(f"error: {outside}: --about f: not inside the root")


def test_record_errors_around_the_command(root: Path) -> None:
    res = invoke("record", "--id", "EV-x", "--kind", "tests")
    assert res.exit_code == 2 and err_lines(res) == [
        "error: CMD: no command given (cageverify record --id ID --kind KIND -- CMD ...)"]
    res = invoke("record", "--id", "EV-x", "--kind", "tests", "--", "no-such-program-cageverify")
    assert res.exit_code == 2
    (line,) = err_lines(res)
    assert line.startswith("error: no-such-program-cageverify: cannot run")
    res = invoke("record", "--id", "EV-x", "--kind", "tests", "--artefact", "never.txt", "--evidence", "ev",
                 "--", *py("pass"))
    assert res.exit_code == 2 and err_lines(res) == ["error: never.txt: artefacts: does not exist: cannot "
                                                     "fingerprint it"]
    assert not (root / "ev").exists()
    (root / "bad.json").write_text("[1, 2]")
    res = invoke("record", "--id", "EV-x", "--kind", "tests", "--figures", "bad.json", "--", *py("pass"))
    assert res.exit_code == 2 and err_lines(res) == ["error: bad.json: --figures: must hold a JSON object of figures"]


# ------------------------------------------------------------------ report check / build


CASE = """schema = 1
title = "a small case"

[[evidence]]
id = "EV-a"
kind = "tests"
text = "suite a"
produce = "cageverify record --id EV-a --kind tests -- python -m pytest a"

[[evidence]]
id = "EV-b"
kind = "tests"
text = "suite b"

[[goal]]
id = "G0"
text = "the system is fine"
supported_by = ["Sn-a", "Sn-b"]

[[solution]]
id = "Sn-a"
text = "suite a"
evidence = ["EV-a"]

[[solution]]
id = "Sn-b"
text = "suite b"
evidence = ["EV-b"]
"""


def put(root: Path, rid: str, verdict: str, exits: int | None = None) -> ev.Evidence:
    """A record of kind tests about f.txt, whose recheck command exits with ``exits``
    (default: the code of its verdict): ``cageverify record`` of a script of the root
    (the re-run writes its record into scratch/, so the one in ev/ stays as it is)."""
    code = {"pass": 0, "fail": 1, "inconclusive": 3}[verdict] if exits is None else exits
    (root / "f.txt").write_text("f\n")
    (root / f"exit{code}.py").write_text(f"raise SystemExit({code})\n")
    command = ["cageverify", "record", "--id", rid, "--kind", "tests", "--evidence", "scratch", "--",
               "python", f"exit{code}.py"]
    rec = ev.make(id=rid, kind="tests", command=command, verdict=verdict, root=root,
                  about={"f": "f.txt"}, packages=(), code=CODE)
    ev.write_to(root / "ev", rec)
    return rec


CODE = ev.CodeVersion("a" * 40, False, "2024-12-16T16:24:00+00:00")


def case(root: Path, text: str = CASE) -> Path:
    p = root / "case.toml"
    p.write_text(text)
    return p


def test_check_passes_a_supported_case(root: Path) -> None:
    case(root)
    put(root, "EV-a", "pass")
    put(root, "EV-b", "pass")
    res = invoke("report", "check", "--case", "case.toml", "--evidence", "ev", "--root", ".")
    assert res.exit_code == 0, res.output
    assert "root claim G0: supported" in res.stdout and "failures: 0" in res.stdout
    assert "evidence: 2 supported" in res.stdout
    res = invoke("report", "check", "--case", "case.toml", "--evidence", "ev", "--json")
    doc = json.loads(res.stdout)
    assert res.exit_code == 0 and doc["root_supported"] is True
    assert doc["evidence"] == {"EV-a": "supported", "EV-b": "supported"} and len(doc["digest"]) == 64


def test_check_fails_on_a_failed_record_and_strict_on_a_missing_one(root: Path) -> None:
    case(root)
    put(root, "EV-a", "pass")
    res = invoke("report", "check", "--case", "case.toml", "--evidence", "ev")
    assert res.exit_code == 0, res.output  # a missing record alone is no failure ...
    res = invoke("report", "check", "--case", "case.toml", "--evidence", "ev", "--strict")
    assert res.exit_code == 1 and "Sn-b missing" in res.stdout  # ... unless strict
    put(root, "EV-b", "fail")
    res = invoke("report", "check", "--case", "case.toml", "--evidence", "ev")
    assert res.exit_code == 1 and "failures: 1" in res.stdout and "Sn-b failed" in res.stdout
    assert "root claim G0: failed" in res.stdout


@pytest.mark.parametrize(("setup", "args", "start"), [
    ("badcase", [], "error: case.toml: not valid TOML"),
    ("nocase", [], "error: case.toml: no such file"),
    ("evfile", [], "error: ev: --evidence: not a folder"),
    ("ok", ["--root", "nowhere"], "error: nowhere: --root: not a folder"),
])
@pytest.mark.parametrize("command", ["check", "build"])
def test_bad_input_is_one_line_and_exit_2(root: Path, setup: str, args: list[str], start: str,
                                          command: str) -> None:
    if setup != "nocase":
        case(root, "schema = [" if setup == "badcase" else CASE)
    put(root, "EV-b", "pass")
    if setup == "evfile":
        shutil.rmtree(root / "ev")
        (root / "ev").write_text("not a folder")
    res = invoke("report", command, "--case", "case.toml", "--evidence", "ev", *args,
                 *(["-o", "out.pdf"] if command == "build" else []))
    assert res.exit_code == 2, res.output
    (line,) = err_lines(res)
    assert line.startswith(start), line
    assert not (root / "out.pdf").exists()


def test_build_writes_the_pdf_and_reports_pages_digest_and_failures(root: Path) -> None:
    case(root)
    put(root, "EV-a", "pass")
    put(root, "EV-b", "fail")
    res = invoke("report", "build", "--case", "case.toml", "--evidence", "ev", "-o", "out/case.pdf")
    assert res.exit_code == 1, res.output  # written, but a solution failed
    pdf = root / "out" / "case.pdf"
    assert pdf.read_bytes().startswith(b"%PDF")
    first = res.stdout.splitlines()[0]
    assert first.startswith("wrote out/case.pdf: ") and " pages, 0 figures" in first
    res = invoke("report", "build", "--case", "case.toml", "--evidence", "ev", "-o", "out/case.pdf", "--json")
    doc = json.loads(res.stdout)
    assert doc["pdf"] == "out/case.pdf" and doc["pages"] >= 1 and doc["failures"][0].startswith("Sn-b failed")
    put(root, "EV-b", "pass")
    res = invoke("report", "build", "--case", "case.toml", "--evidence", "ev", "-o", "out/case.pdf")
    assert res.exit_code == 0 and "failures: 0" in res.stdout


def test_build_refuses_outputs_it_cannot_write(root: Path) -> None:
    case(root)
    put(root, "EV-a", "pass")
    res = invoke("report", "build", "--case", "case.toml", "--evidence", "ev", "-o", "case.txt")
    assert res.exit_code == 2 and err_lines(res) == ["error: case.txt: --output: must end in .pdf"]
    (root / "afile").write_text("")
    res = invoke("report", "build", "--case", "case.toml", "--evidence", "ev", "-o", "afile/x.pdf")
    assert res.exit_code == 2
    (line,) = err_lines(res)
    assert line.startswith("error: afile/x.pdf: --output: cannot write")


# ------------------------------------------------------------------ report recheck


def test_recheck_says_which_records_no_longer_hold(root: Path) -> None:
    put(root, "EV-a", "pass")
    put(root, "EV-b", "pass", exits=1)  # its command now fails
    put(root, "EV-c", "fail")
    res = invoke("report", "recheck", "--evidence", "ev", "--root", ".")
    assert res.exit_code == 1, res.output
    out = res.stdout.splitlines()
    assert "EV-a: holds (exit 0)" in out and "EV-c: holds (exit 1)" in out
    assert "EV-b: NO LONGER HOLDS: exit code 1, expected 0 (verdict pass)" in out
    assert out[-1] == "2 of 3 records hold"
    res = invoke("report", "recheck", "--evidence", "ev", "--id", "EV-a", "--id", "EV-c")
    assert res.exit_code == 0 and res.stdout.splitlines()[-1] == "2 of 2 records hold"
    res = invoke("report", "recheck", "--evidence", "ev", "--id", "EV-b", "--json")
    assert res.exit_code == 1
    assert [(o["id"], o["holds"], o["returncode"]) for o in json.loads(res.stdout)] == [("EV-b", False, 1)]
    (root / "f.txt").write_text("changed\n")
    res = invoke("report", "recheck", "--evidence", "ev", "--id", "EV-a")
    assert res.exit_code == 1 and "input changed since the record" in res.stdout


def test_recheck_of_an_unknown_id_is_bad_input(root: Path) -> None:
    put(root, "EV-a", "pass")
    res = invoke("report", "recheck", "--evidence", "ev", "--id", "EV-zzz")
    assert res.exit_code == 2 and err_lines(res) == ["error: ev: no evidence record EV-zzz"]


def test_report_check_and_strict_aliases_on_the_committed_case() -> None:
    """`cageverify report --check [--strict]` validates without rendering (the committed case
    fails: the paper's TH cage is discontinuous, and the envelope and RSS are refuted)."""
    from tests.conftest import run_cli

    repo = Path(__file__).resolve().parents[1]
    proc = run_cli("report", "--check", cwd=repo)
    assert proc.returncode == 1 and "root claim G0: failed" in proc.stdout, proc.stderr
    assert "TH.continuity" in proc.stdout
    strict = run_cli("report", "--check", "--strict", cwd=repo)
    assert strict.returncode == 1 and "undeveloped" in strict.stdout


def test_a_corrupt_record_is_named_with_its_command_and_fails_check(root: Path) -> None:
    case(root)
    put(root, "EV-b", "pass")
    (root / "ev" / "EV-a.json").write_text("{")
    for command in ("check", "build"):
        res = invoke("report", command, "--case", "case.toml", "--evidence", "ev",
                     *(["-o", "out.pdf"] if command == "build" else []))
        assert res.exit_code == 1, res.output
        assert "  EV-a missing: corrupt record: ev/EV-a.json: not JSON" in res.stdout
        assert "    regenerate with: cageverify record --id EV-a --kind tests -- python -m pytest a" in res.stdout
        assert not err_lines(res)
    assert (root / "out.pdf").read_bytes().startswith(b"%PDF")


def test_check_names_every_record_that_is_not_supported_and_the_issue_date(root: Path) -> None:
    case(root)
    put(root, "EV-b", "fail")
    res = invoke("report", "check", "--case", "case.toml", "--evidence", "ev")
    lines = res.stdout.splitlines()
    assert "issue date: 2024-12-16 (commit aaaaaaaaaaaa)" in lines
    assert "  EV-a missing: no evidence record" in lines
    assert "    regenerate with: cageverify record --id EV-a --kind tests -- python -m pytest a" in lines
    assert "  EV-b failed: verdict fail" in lines
    doc = json.loads(invoke("report", "check", "--case", "case.toml", "--evidence", "ev", "--json").stdout)
    assert [(r["id"], r["state"]) for r in doc["not_supported"]] == [("EV-a", "missing"), ("EV-b", "failed")]
    assert doc["issue_date"] == "2024-12-16" and doc["provenance_problems"] == []


def test_a_long_reason_is_one_line_cut_in_the_summary_and_whole_in_json(root: Path) -> None:
    case(root)
    rec = put(root, "EV-b", "fail")
    ev.write_to(root / "ev", dataclasses.replace(rec, figures={"reason": "x " * 5000}))
    res = invoke("report", "check", "--case", "case.toml", "--evidence", "ev")
    (line,) = [x for x in res.stdout.splitlines() if x.startswith("  EV-b failed")]
    assert len(line) < 400 and line.endswith("more characters)")
    doc = json.loads(invoke("report", "check", "--case", "case.toml", "--evidence", "ev", "--json").stdout)
    assert len(doc["not_supported"][1]["reason"]) > 10000


def test_check_id_decides_by_the_records_named(root: Path) -> None:
    case(root)
    put(root, "EV-a", "pass")
    put(root, "EV-b", "fail")
    assert invoke("report", "check", "--case", "case.toml", "--evidence", "ev").exit_code == 1
    res = invoke("report", "check", "--case", "case.toml", "--evidence", "ev", "--id", "EV-a")
    assert res.exit_code == 0 and "failures: 0" in res.stdout
    res = invoke("report", "check", "--case", "case.toml", "--evidence", "ev", "--id", "EV-a", "--id", "EV-b")
    assert res.exit_code == 1 and "  EV-b failed: verdict fail" in res.stdout.split("failures: 1")[1]
    res = invoke("report", "check", "--case", "case.toml", "--evidence", "ev", "--id", "EV-nope")
    assert res.exit_code == 2 and err_lines(res) == [
        "error: ev: --id: no evidence record EV-nope (neither in the case's catalogue nor in the folder)"]


@pytest.mark.parametrize("command", ["check", "build", "recheck"])
def test_an_internal_error_is_one_line_and_exit_3(root: Path, command: str, monkeypatch: pytest.MonkeyPatch) -> None:
    from reportlab.platypus.doctemplate import LayoutError

    from cageverify.report import builder, render

    case(root)
    put(root, "EV-a", "pass")

    def layout(*args: object) -> tuple[bytes, int]:
        raise LayoutError("Flowable <Table@0x7F 17 rows x 5 cols(tallest row 2539.8)> too large on page 11")

    def bug(*args: object, **kw: object) -> object:
        raise KeyError("a bug")

    if command == "build":
        monkeypatch.setattr(render, "render", layout)
    else:
        monkeypatch.setattr(builder, "load_records" if command == "check" else "recheck", bug)
        monkeypatch.setattr("cageverify.report.recheck", bug)
    args = {"check": ["report", "check", "--case", "case.toml"], "build": ["report", "build", "--case", "case.toml",
            "-o", "out.pdf"], "recheck": ["report", "recheck"]}[command]
    res = invoke(*args, "--evidence", "ev")
    assert res.exit_code == 3, res.output
    (line,) = err_lines(res)
    assert line.startswith("error: internal error of cageverify: ")
    assert "Traceback" not in res.output
    if command == "build":
        assert line == ("error: internal error of cageverify: the PDF could not be made: LayoutError: Flowable "
                        "<Table@0x7F 17 rows x 5 cols(tallest row 2539.8)> too large on page 11")
        assert not (root / "out.pdf").exists()


def test_strict_fails_on_a_record_that_is_not_reproducible(root: Path) -> None:
    case(root)
    put(root, "EV-a", "pass")
    rec = put(root, "EV-b", "pass")
    assert invoke("report", "check", "--case", "case.toml", "--evidence", "ev", "--strict").exit_code == 0
    ev.write_to(root / "ev", dataclasses.replace(rec, reproducible=False))
    assert invoke("report", "check", "--case", "case.toml", "--evidence", "ev").exit_code == 0
    res = invoke("report", "check", "--case", "case.toml", "--evidence", "ev", "--strict")
    assert res.exit_code == 1
    assert "  EV-b not reproducible: a wall-clock guard cut a verdict short" in res.stdout.splitlines()
