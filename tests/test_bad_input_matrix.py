"""Every reader of every command, handed every kind of hostile or broken file.

A table of readers (a command line with a slot for one file, and how to make a valid one)
crossed with the generic corruptions of :mod:`tests.badinput` (empty, garbage, truncated,
nested 100,000 deep, 200 MB, a folder, a dangling link, a FIFO) and, for the TOML and
JSON readers, content cases (a huge exponent, NaN as a string, a control character in a
name, a duplicate key). Each must end within seconds with exit 2 and one line on stderr
that names the file; the valid file at a path with spaces must work as the plain one.
``bench/bench_bad_input.py`` runs the same table in subprocesses and prints the matrix with
times and peak memory.
"""

from __future__ import annotations

import functools
import shutil
import tempfile
from pathlib import Path

import pytest

from tests.badinput import DEADLINE_S, Reader, corruptions, run_main, with_spaces, write
from tests.conftest import REPO

SPEC = REPO / "cageverify" / "specs" / "kuutti2021.toml"
SCENARIO = REPO / "cageverify" / "scenarios" / "slow_lead.toml"
CASE = REPO / "examples" / "cases" / "ddpg_seed0.training.0.collision_00036"
LEDGER = REPO / "proofs" / "kuutti2021"
RUN = REPO / "training" / "runs" / "ddpg_sc" / "seed0"


def _copy(src: Path, name: str | None = None):  # type: ignore[no-untyped-def]
    def make(d: Path) -> Path:
        d.mkdir(parents=True, exist_ok=True)
        dst = d / (name or src.name)
        if src.is_dir():
            shutil.copytree(src, dst)
        else:
            shutil.copy(src, dst)
        return dst
    return make


def _ledger(d: Path) -> Path:
    dst = d / "ledger"
    dst.mkdir(parents=True)
    shutil.copy(LEDGER / "ledger.json", dst / "ledger.json")
    shutil.copytree(LEDGER / "smtlib", dst / "smtlib")
    return dst


def _trace(d: Path) -> Path:
    shutil.copytree(CASE, d / "case")
    return d / "case" / "trace.parquet"


def _run_folder(d: Path) -> Path:
    dst = d / "run"
    dst.mkdir(parents=True)
    for f in ("config.json", "metrics.jsonl"):
        shutil.copy(RUN / f, dst / f)
    return dst


READERS = [
    Reader("prove SPEC", ("prove", "{}"), _copy(SPEC, "spec.toml"), "toml"),
    Reader("plot SPEC", ("plot", "{}", "-o", "{out}/cages.png"), _copy(SPEC, "spec.toml"), "toml"),
    Reader("envelope SPEC --at", ("envelope", "{}", "--at", "v=25,th=2,closing=0,mu=0.8,decel=6", "--horizon", "1"),
           _copy(SPEC, "spec.toml"), "toml"),
    Reader("simulate --scenario", ("simulate", "--scenario", "{}", "--out", "{out}/traces"),
           _copy(SCENARIO, "scenario.toml"), "toml"),
    Reader("audit TRACE", ("audit", "{}"), _trace, "binary"),
    Reader("check-ledger DIR", ("check-ledger", "{}"), _ledger, "json", names="ledger.json"),
    Reader("replay CASE", ("replay", "{}", "--no-policy"), _copy(CASE, "case"), "json", names="case.json"),
    Reader("replay CASE (actions)", ("replay", "{}", "--no-policy"), _copy(CASE, "case"), "binary",
           names="actions.npy"),
    Reader("replay CASE (scenario)", ("replay", "{}", "--no-policy"), _copy(CASE, "case"), "toml",
           names="scenario.toml"),
    Reader("report check --case", ("report", "check", "--case", "{}", "--evidence",
                                   str(REPO / "reports" / "evidence"), "--root", str(REPO)),
           _copy(REPO / "reports" / "safety_case.toml", "case.toml"), "toml"),
    Reader("train CONFIG", ("train", "{}", "--episodes", "1", "-o", "{out}/run"),
           _copy(REPO / "training" / "ddpg.toml", "ddpg.toml"), "toml"),
    Reader("train-a2c CONFIG", ("train-a2c", "{}", "-o", "{out}/run"),
           _copy(REPO / "training" / "a2c.toml", "a2c.toml"), "toml"),
    Reader("plot-training RUN (metrics)", ("plot-training", "{}", "-o", "{out}/t.png"), _run_folder, "jsonl",
           names="metrics.jsonl"),
    Reader("plot-training RUN (config)", ("plot-training", "{}", "-o", "{out}/t.png"), _run_folder, "json",
           names="config.json"),
]



def _card(d: Path) -> Path:
    d.mkdir(parents=True, exist_ok=True)
    for f in ("acc_linear.card.toml", "acc_linear.onnx"):
        shutil.copy(REPO / "examples" / "onnx" / f, d / f)
    return d / "acc_linear.card.toml"


def _onnx_model(d: Path) -> Path:
    _card(d)
    return d


def _checkpointed_run(d: Path) -> Path:
    """A run folder with a checkpoint of a tiny config (trained once per process, then copied)."""
    src = _tiny_run()
    dst = d / "run"
    shutil.copytree(src, dst)
    return dst


_TINY_CFG = ('name = "tiny"\nepisodes = 2\nnum_envs = 2\nepisode_steps = 50\nwarmup_steps = 20\n'
             'replay_size = 500\n')


@functools.cache
def _tiny_run() -> Path:
    import atexit

    from cageverify.train import config as cfgmod
    from cageverify.train.trainer import main

    root = Path(tempfile.mkdtemp(prefix="cageverify-tiny-run-"))
    atexit.register(shutil.rmtree, root, True)
    (root / "tiny.toml").write_text(_TINY_CFG)
    main(cfgmod.load(root / "tiny.toml"), root / "run")
    return root / "run"


def _tiny_config_beside(slot: Path) -> Path:
    cfg = slot.parent / "tiny.toml"
    cfg.write_text(_TINY_CFG)
    return cfg


READERS += [
    Reader("evaluate naturalistic CARD", ("evaluate", "naturalistic", "{}", "--episodes", "1", "-o", "{out}/c"),
           _card, "toml"),
    Reader("evaluate naturalistic CARD (model)", ("evaluate", "naturalistic", "{}/acc_linear.card.toml",
                                                  "--episodes", "1", "-o", "{out}/c"),
           _onnx_model, "binary", names="acc_linear.onnx"),
    Reader("lipschitz POLICY (card)", ("lipschitz", "{}"),
           _copy(REPO / "training" / "runs" / "shallow_ddpg" / "seed0" / "policy", "policy"), "json",
           names="policy.json"),
    Reader("lipschitz POLICY (weights)", ("lipschitz", "{}"),
           _copy(REPO / "training" / "runs" / "shallow_ddpg" / "seed0" / "policy", "policy"), "binary",
           names="policy.pt"),
    Reader("train --resume (checkpoint)", ("train", "{cfg}", "-o", "{}", "--resume"), _checkpointed_run,
           "binary", names="checkpoint.pt"),
]

#: readers whose valid run is too slow to repeat here (the spaces case): train runs an episode
_SLOW_VALID = {"train CONFIG", "train-a2c CONFIG", "envelope SPEC --at", "evaluate naturalistic CARD",
               "evaluate naturalistic CARD (model)", "lipschitz POLICY (card)", "lipschitz POLICY (weights)",
               "train --resume (checkpoint)"}


def _argv(reader: Reader, slot: Path, out: Path) -> list[str]:
    argv = [a.replace("{}", str(slot)).replace("{out}", str(out)) for a in reader.argv]
    if "{cfg}" in argv:
        argv[argv.index("{cfg}")] = str(_tiny_config_beside(slot))
    return argv


CORRUPTIONS = ["empty", "garbage", "truncated", "deep-nesting", "200MB", "folder", "dangling-symlink", "fifo"]


def _cases(readers: list[Reader] = READERS) -> list[tuple[Reader, str]]:
    return [(r, c) for r in readers for c in CORRUPTIONS]


@pytest.mark.parametrize(("reader", "case"), _cases(), ids=[f"{r.name} / {c}" for r, c in _cases()])
def test_a_broken_file_is_one_line_naming_it_and_exit_2(reader: Reader, case: str, tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    slot = dict(corruptions(reader, tmp_path / "in")).get(case)
    assert slot is not None
    (tmp_path / "out").mkdir()
    target = slot / reader.names if reader.names else slot
    got = run_main(_argv(reader, slot, tmp_path / "out"), capsys, tmp_path)
    assert "Traceback" not in got.stderr, got.stderr
    if case == "truncated" and reader.kind == "toml" and got.code != 2:
        pytest.fail(f"a truncated TOML file gave exit {got.code}: {got.stderr}")
    assert got.code == 2, (got.code, got.stderr[-2000:])
    assert len(got.lines) == 1, got.lines
    assert got.lines[0].startswith("error: "), got.lines
    assert target.name in got.lines[0], got.lines
    assert got.seconds < DEADLINE_S


@pytest.mark.parametrize("reader", [r for r in READERS if r.name not in _SLOW_VALID], ids=lambda r: r.name)
def test_the_valid_file_at_a_path_with_spaces_works(reader: Reader, tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    slot = with_spaces(reader, tmp_path)
    assert " " in str(slot)
    (tmp_path / "out").mkdir()
    got = run_main(_argv(reader, slot, tmp_path / "out"), capsys, tmp_path)
    assert got.code in reader.valid_exit, (got.code, got.stderr[-2000:])
    assert "Traceback" not in got.stderr


#: content cases of TOML readers: (id, text appended or substituted, what the line must say)
TOML_CONTENT = [
    ("huge-exponent", lambda t: t.replace("= 1.6", "= 1e999999999", 1), "exponent"),
    ("duplicate-key", lambda t: t + "\nname = 'again'\n", "not valid TOML"),
    ("control-char-name", lambda t: t.replace('name = "kuutti2021"', 'name = "a\\u001b[2Jb"'), "U+001B"),
    ("rtl-override-name", lambda t: t.replace('name = "TH"', 'name = "T\\u202eH"', 1), "U+202E"),
    ("nan-string", lambda t: t.replace("intercept = 1 }", 'intercept = "nan" }', 1), "non-finite"),
    ("5000-digits", lambda t: t.replace("= 1.6", "= 1." + "6" * 5000, 1), "digits"),
    ("missing-key", lambda t: t.replace('name = "kuutti2021"\n', ""), "missing"),
]


@pytest.mark.parametrize(("cid", "edit", "says"), TOML_CONTENT, ids=[c[0] for c in TOML_CONTENT])
@pytest.mark.parametrize("command", [("prove", "{}"), ("plot", "{}", "-o", "{out}/c.png")], ids=["prove", "plot"])
def test_hostile_spec_content_is_named_in_one_line(cid: str, edit, says: str, command: tuple[str, ...],  # type: ignore[no-untyped-def]
                                                  tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    text = SPEC.read_text()
    bad = edit(text)
    assert bad != text, cid
    path = write(tmp_path / "bad spec.toml", bad)
    got = run_main([a.replace("{}", str(path)).replace("{out}", str(tmp_path)) for a in command], capsys, tmp_path)
    assert got.code == 2, (got.code, got.stderr)
    assert len(got.lines) == 1 and "bad spec.toml" in got.lines[0], got.lines
    assert says.lower() in got.lines[0].lower(), got.lines
    assert "\x1b" not in got.stderr and "\u202e" not in got.stderr  # never printed raw to a terminal
    assert got.seconds < DEADLINE_S


# ---------------------------------------------------------------- evidence records

EVIDENCE = REPO / "reports" / "evidence"


def _evidence_folder(d: Path) -> Path:
    dst = d / "evidence"
    dst.mkdir(parents=True)
    shutil.copy(EVIDENCE / "EV-rss.json", dst / "EV-rss.json")
    return dst


#: the checkers of evidence: a broken record is what they exist to find, so it is a finding
#: (exit 1) that names the record, not bad input; but never a traceback, a hang or a pass
EVIDENCE_READERS = [
    Reader("recheck --evidence", ("recheck", "--evidence", "{}", "--id", "EV-rss"), _evidence_folder, "json",
           names="EV-rss.json"),
    Reader("report check --evidence", ("report", "check", "--case", str(REPO / "reports" / "safety_case.toml"),
                                       "--evidence", "{}", "--id", "EV-rss"), _evidence_folder, "json",
           names="EV-rss.json"),
]


@pytest.mark.parametrize(("reader", "case"), _cases(EVIDENCE_READERS),
                         ids=[f"{r.name} / {c}" for r, c in _cases(EVIDENCE_READERS)])
def test_a_broken_evidence_record_is_a_finding_naming_it(reader: Reader, case: str, tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    slot = dict(corruptions(reader, tmp_path / "in")).get(case)
    assert slot is not None
    got = run_main(_argv(reader, slot, tmp_path), capsys, tmp_path)
    out = got.stdout + got.stderr
    assert "Traceback" not in out, out
    assert got.code == 1, (got.code, out[-2000:])
    assert "EV-rss.json" in out and "corrupt" in out, out
    assert got.seconds < DEADLINE_S
