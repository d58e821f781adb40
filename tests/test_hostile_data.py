"""Hostile and malformed data on the paths of issue 14 that run code or decide success.

* ``train --resume``: a checkpoint is loaded weights-only and checked part by part, so a
  pickle whose ``__reduce__`` runs code is refused unrun, and a malformed one is one line;
* ``report recheck``: a record's command runs only if it is one of cageverify's own
  evidence-writing commands, under a time limit that kills its whole process group;
* ``report check|build|recheck``: a missing or empty evidence folder is bad input, never
  "0 of 0 records hold";
* ONNX cards pin their model by SHA-256: a swapped model is refused;
* the readers of records, digest lists, policy cards and training metrics refuse a FIFO, a
  folder, a dangling link, deep nesting and non-finite numbers with one line, in seconds.

A test whose docstring starts with "Pins:" names the defect it pins and fails on the code
before the fix (the payload ran, a hang, a traceback, a silent acceptance or a wrong exit
code); the table rows around them cover the other bad inputs of the same readers.
"""

from __future__ import annotations

import io
import math
import os
import shutil
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
import typer
from typer.testing import CliRunner, Result

from cageverify import evidence as ev
from cageverify.cli.report import record, report_app
from cageverify.errors import InputError
from cageverify.train.config import TrainConfig
from cageverify.train.trainer import CHECKPOINT, Learner, main
from tests.badinput import deadline
from tests.conftest import run_cli, stderr_lines

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples" / "onnx"
#: a learner small enough to build in milliseconds (the deep actor, a short window)
TINY = {"episodes": 2, "num_envs": 2, "episode_steps": 40, "warmup_steps": 10, "replay_size": 200,
        "seq_len": 4, "batch_size": 8}
CODE = ev.CodeVersion("a" * 40, False, "2024-12-16T16:24:00+00:00")




def one_line(err: InputError, source: Path) -> str:
    line = err.line()
    assert "\n" not in line and err.source == str(source), line
    return line


# ====================================================================== checkpoints


class _Plant:
    """Unpickling it calls ``open(marker, "w")``: the marker file says the pickle ran code."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[Callable[..., Any], tuple[str, str]]:
        return (open, (str(self.marker), "w"))


def _planted_run(tmp_path: Path) -> tuple[Path, Path]:
    run, marker = tmp_path / "run", tmp_path / "MARKER"
    run.mkdir()
    torch.save({"config": {}, "actor": _Plant(marker), "counters": {"round": 0}}, run / CHECKPOINT)
    return run, marker


def test_resume_never_runs_the_code_a_checkpoint_pickle_names(tmp_path: Path) -> None:
    """Pins: trainer.main loaded checkpoint.pt with weights_only=False, so the pickle ran open()."""
    run, marker = _planted_run(tmp_path)
    with pytest.raises(InputError) as err:
        main(TrainConfig(**TINY), run, resume=True)
    assert not marker.exists(), "the checkpoint's pickle ran code"
    line = one_line(err.value, run / CHECKPOINT)
    assert line.startswith(f"{run / CHECKPOINT}: not a weights-only checkpoint (its pickle names io.open")
    assert line.endswith("refused, nothing in it was run")


def test_train_resume_of_a_planted_checkpoint_is_exit_2_and_one_line(tmp_path: Path) -> None:
    """Pins the same defect through the console script: the payload never runs, exit 2, one line."""
    run, marker = _planted_run(tmp_path)
    cfg = tmp_path / "tiny.toml"
    cfg.write_text('name = "tiny"\n' + "".join(f"{k} = {v}\n" for k, v in TINY.items()))
    proc = run_cli("train", cfg, "-o", run, "--resume")
    assert not marker.exists(), "the checkpoint's pickle ran code"
    lines = stderr_lines(proc)
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert "checkpoint.pt: not a weights-only checkpoint" in lines[0] and "Traceback" not in proc.stderr


def _trained(cfg: TrainConfig, seed: int = 0) -> Learner:
    """A learner with a filled replay memory and a few updates: Adam moments, counters, streams."""
    learner = Learner(cfg)
    rng = np.random.default_rng(seed)
    streams = np.arange(cfg.num_envs)
    for _ in range(3 * cfg.window):
        learner.replay.add(streams, rng.normal(size=(cfg.num_envs, 4)).astype(np.float32),
                           rng.uniform(-1, 1, cfg.num_envs).astype(np.float32),
                           rng.normal(size=cfg.num_envs).astype(np.float32),
                           rng.normal(size=(cfg.num_envs, 4)).astype(np.float32),
                           np.zeros(cfg.num_envs, np.float32), np.zeros(cfg.num_envs, np.int64))
    learner.update()
    learner.update()
    learner.round, learner.env_steps, learner.episodes_logged, learner.collisions = 3, 77, 6, 1
    learner.wall_s = 1.25
    return learner


def _same(a: object, b: object) -> bool:
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple):
        return isinstance(b, list | tuple) and len(a) == len(b) and all(map(_same, a, b))
    return type(a) is type(b) and a == b


def test_a_checkpoint_round_trips_through_the_weights_only_loader(tmp_path: Path) -> None:
    """Everything a checkpoint holds (tensors, optimiser state, numpy bit-generator states,
    counters) loads weights-only, and the resumed learner continues exactly."""
    cfg = TrainConfig(**TINY)
    a = _trained(cfg)
    a.save(tmp_path)
    b = Learner(cfg)
    b.resume(tmp_path / CHECKPOINT)
    assert _same(a.state(), b.state())
    assert a.update() == b.update()
    assert a.noise_rng.standard_normal(3).tolist() == b.noise_rng.standard_normal(3).tolist()
    assert (tmp_path / CHECKPOINT).stat().st_size < a.max_checkpoint_bytes()


def test_the_checkpoint_bound_of_the_default_config_is_generous() -> None:
    """The default config's checkpoint is about 50 MiB (a 1e6-step replay memory): the bound is
    more than twice that, and far below a file that would exhaust memory."""
    bound = Learner(TrainConfig()).max_checkpoint_bytes()
    assert 100 * 2**20 < bound < 200 * 2**20


def _bad_states() -> list[tuple[str, Callable[[dict[str, Any]], object], str | None, str]]:
    def put(path: str, value: object) -> Callable[[dict[str, Any]], object]:
        def f(st: dict[str, Any]) -> object:
            *head, last = path.split(".")
            d = st
            for k in head:
                d = d[k]
            d[last] = value
            return st
        return f

    def drop(path: str) -> Callable[[dict[str, Any]], object]:
        def f(st: dict[str, Any]) -> object:
            *head, last = path.split(".")
            d = st
            for k in head:
                d = d[k]
            del d[last]
            return st
        return f

    return [
        ("not a dict", lambda st: [1, 2, 3], None, "must be a dict, not list"),
        ("missing counters", drop("counters"), "counters", "missing"),
        ("unknown key", put("extra", 1), "extra", "unknown key"),
        ("config not a table", put("config", "ddpg"), "config", "must be a table"),
        ("another network size", put("config.hidden", 64), "config.hidden", "not a checkpoint of this run"),
        ("actor not a state dict", put("actor", [1, 2]), "actor", "must be a state dict"),
        ("actor of another shape", put("actor", {"ff.0.weight": torch.zeros(3)}), "actor", "does not fit"),
        ("optimiser empty", put("opt_a", {}), "opt_a", "does not fit the config's optimiser"),
        ("replay shape", put("replay.obs", torch.zeros(2, 3, 4)), "replay.obs", "of shape [2, 3, 4]"),
        ("replay dtype", put("replay.head", torch.zeros(2, dtype=torch.float32)), "replay.head", "float32"),
        ("replay head out of range", put("replay.head", torch.tensor([0, 10**6])), "replay.head", "must lie in"),
        ("replay key missing", drop("replay.count"), "replay.count", "missing"),
        ("rng of another kind", put("noise_rng", {"bit_generator": "MT19937", "state": {}}), "noise_rng",
         "PCG64"),
        ("rng state garbage", put("sample_rng.state", "x"), "sample_rng", "not a bit generator state"),
        ("torch rng", put("torch_rng", torch.zeros(3, dtype=torch.uint8)), "torch_rng", "tensor of shape"),
        ("counter a float", put("counters.round", 1.5), "counters.round", "non-negative integer"),
        ("counter a bool", put("counters.updates", True), "counters.updates", "non-negative integer"),
        ("counter negative", put("counters.env_steps", -1), "counters.env_steps", "non-negative integer"),
        ("counter a string", put("counters.collisions", "3"), "counters.collisions", "non-negative integer"),
        ("counter missing", drop("counters.episodes_logged"), "counters.episodes_logged", "missing"),
        ("wall time nan", put("counters.wall_s", math.nan), "counters.wall_s", "non-negative number"),
    ]


@pytest.mark.parametrize(("mutate", "field", "problem"), [c[1:] for c in _bad_states()],
                         ids=[c[0] for c in _bad_states()])
def test_a_malformed_checkpoint_is_one_line_naming_the_field(tmp_path: Path, mutate: Callable[[dict[str, Any]], object],
                                                             field: str | None, problem: str) -> None:
    """Pins: load_state used whatever the checkpoint held (setattr of any counter, broadcasting
    replay arrays, KeyError and RuntimeError tracebacks)."""
    cfg = TrainConfig(**TINY)
    st = _trained(cfg).state()
    path = tmp_path / CHECKPOINT
    torch.save(mutate(st), path)
    with pytest.raises(InputError) as err:
        Learner(cfg).resume(path)
    line = one_line(err.value, path)
    assert err.value.field == field and problem in err.value.problem, line


def _corrupt_files() -> list[tuple[str, Callable[[Path, bytes], None], str]]:
    def write(data: Callable[[bytes], bytes]) -> Callable[[Path, bytes], None]:
        return lambda p, good: p.write_bytes(data(good))

    def huge(p: Path, good: bytes) -> None:
        with open(p, "wb") as f:  # sparse: refused by its size, never read
            f.truncate(64 * 2**20)

    return [
        ("empty", write(lambda g: b""), "not a PyTorch checkpoint"),
        ("garbage", write(lambda g: bytes(range(256)) * 16), "not a weights-only checkpoint"),
        ("truncated", write(lambda g: g[: len(g) // 2]), "not a PyTorch checkpoint"),
        ("too large", huge, "accepted here"),
        ("folder", lambda p, g: p.mkdir(), "is a folder"),
        ("dangling link", lambda p, g: p.symlink_to(p.parent / "gone"), "dangling symbolic link"),
        ("fifo", lambda p, g: os.mkfifo(p), "not a regular file"),
    ]


@pytest.mark.parametrize(("make", "problem"), [c[1:] for c in _corrupt_files()], ids=[c[0] for c in _corrupt_files()])
def test_a_corrupt_checkpoint_file_is_one_line(tmp_path: Path, make: Callable[[Path, bytes], None],
                                               problem: str) -> None:
    cfg = TrainConfig(**TINY)
    buf = io.BytesIO()
    torch.save(_trained(cfg).state(), buf)
    run = tmp_path / "run"
    run.mkdir()
    make(run / CHECKPOINT, buf.getvalue())
    t = time.perf_counter()
    with deadline(30), pytest.raises(InputError) as err:
        main(cfg, run, resume=True)
    assert time.perf_counter() - t < 30
    assert problem in one_line(err.value, run / CHECKPOINT)


# ====================================================================== recheck


def make_app() -> typer.Typer:
    app = typer.Typer()
    app.add_typer(report_app, name="report")
    app.command("record", context_settings={"allow_extra_args": True, "ignore_unknown_options": True})(record)
    return app


def invoke(*args: str) -> Result:
    return CliRunner().invoke(make_app(), list(args))


def err_lines(res: Result) -> list[str]:
    return [line for line in res.stderr.splitlines() if line.strip()]


@pytest.fixture
def root(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "f.txt").write_text("f\n")
    return tmp_path


def put(root: Path, rid: str, recheck: list[str], verdict: str = "pass") -> Path:
    rec = ev.make(id=rid, kind="tests", command=recheck, verdict=verdict, root=root, about={"f": "f.txt"},
                  packages=(), code=CODE)
    return ev.write_to(root / "ev", rec)


def recorded(rid: str, *cmd: str) -> list[str]:
    """A ``cageverify record`` command line, as the record command stores it (its own record
    goes to scratch/, so the record under test stays as written)."""
    return ["cageverify", "record", "--id", rid, "--kind", "tests", "--evidence", "scratch", "--", *cmd]


def _refused_commands(marker: Path) -> list[tuple[str, list[str], str, str]]:
    touch = f"open({str(marker)!r}, 'w')"
    return [
        ("a shell", ["sh", "-c", f"touch {marker}"], "recheck", "not a cageverify command: refused to run"),
        ("another program", [sys.executable, "-c", touch], "recheck", "not a cageverify command"),
        ("a cageverify command that writes no evidence", ["cageverify", "report", "build"], "recheck",
         "not a cageverify command"),
        ("the bare program", ["cageverify"], "recheck", "not a cageverify command"),
        ("record of python -c", recorded("EV-x", "python", "-c", touch), "recheck[10]",
         "not the checkout's tests or one of its scripts"),
        ("record of a shell", recorded("EV-x", "sh", "-c", f"touch {marker}"), "recheck[9]",
         "not the checkout's tests"),
        ("record of a script in the evidence folder", recorded("EV-x", "python", "ev/plant.py"), "recheck[10]",
         "lies in the evidence folder"),
        ("record of pytest loading a plugin", recorded("EV-x", "python", "-m", "pytest", "-p", "plant", "t.py"),
         "recheck[12]", "loads a plugin"),
        ("an absolute path", ["cageverify", "prove", str(marker)], "recheck[2]", "outside the root"),
        ("a path up and out", ["cageverify", "audit", "../../x.parquet"], "recheck[2]", "outside the root"),
        ("a NUL", ["cageverify", "prove", "spec\0.toml"], "recheck[2]", "NUL"),
    ]


@pytest.mark.parametrize("case", range(len(_refused_commands(Path("m")))),
                         ids=[c[0] for c in _refused_commands(Path("m"))])
def test_recheck_runs_only_cageverify_commands(root: Path, case: int) -> None:
    """Pins: recheck ran whatever argv a record named (here: a command that writes a marker)."""
    marker = root / "MARKER"
    _, argv, field, problem = _refused_commands(marker)[case]
    (root / "ev").mkdir()
    (root / "ev" / "plant.py").write_text(f"open({str(marker)!r}, 'w')\n")
    (root / "t.py").write_text("def test_x(): pass\n")
    path = put(root, "EV-x", argv)
    res = invoke("report", "recheck", "--evidence", "ev")
    assert not marker.exists(), "a refused command ran"
    assert res.exit_code == 2, res.output
    (line,) = err_lines(res)
    assert line.startswith(f"error: {path.relative_to(root)}: {field}: ") and problem in line, line


@pytest.mark.parametrize("case", range(len(_refused_commands(Path("m")))),
                         ids=[c[0] for c in _refused_commands(Path("m"))])
def test_the_library_recheck_default_runner_refuses_the_same_commands(root: Path, case: int) -> None:
    """report.builder.recheck's default runner ran any argv with no limit, for library callers."""
    from cageverify.report import builder

    marker = root / "MARKER"
    _, argv, _field, problem = _refused_commands(marker)[case]
    (root / "ev").mkdir()
    (root / "ev" / "plant.py").write_text(f"open({str(marker)!r}, 'w')\n")
    (root / "t.py").write_text("def test_x(): pass\n")
    put(root, "EV-x", argv)
    with pytest.raises(InputError, match=problem.split(":")[0]):
        builder.recheck(root / "ev", root)
    assert not marker.exists(), "a refused command ran"


def test_a_refused_record_stops_the_recheck_before_anything_runs(root: Path) -> None:
    marker = root / "RAN"
    (root / "mark.py").write_text(f"open({str(marker)!r}, 'w')\n")
    put(root, "EV-a", recorded("EV-a", "python", "mark.py"))  # allowed, but sorted first
    put(root, "EV-b", ["sh", "-c", "true"])
    res = invoke("report", "recheck", "--evidence", "ev")
    assert res.exit_code == 2 and "EV-b.json: recheck: not a cageverify command" in res.stderr, res.output
    assert not marker.exists(), "a record ran although another in the folder was refused"
    res = invoke("report", "recheck", "--evidence", "ev", "--id", "EV-a")
    assert res.exit_code == 0 and res.stdout.splitlines()[-1] == "1 of 1 records hold", res.output
    assert marker.exists()


def _alive(pid: int) -> bool:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False
    return fields[0] != "Z"


@pytest.mark.slow
def test_recheck_time_limit_kills_the_whole_process_group(root: Path) -> None:
    """Pins: recheck ran a record's command with no time limit (a record whose command never
    ends hung it), and a command's children outlived it."""
    pids = root / "pids"
    (root / "hang.py").write_text(
        "import os, subprocess, sys, time\n"
        "child = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(600)'])\n"
        f"open({str(pids)!r}, 'w').write(f'{{os.getpid()}} {{child.pid}}')\n"
        "time.sleep(600)\n")
    put(root, "EV-h", recorded("EV-h", "python", "hang.py"))
    t = time.perf_counter()
    res = invoke("report", "recheck", "--evidence", "ev", "--time-limit", "12")
    took = time.perf_counter() - t
    assert res.exit_code == 3, res.output
    out = res.stdout.splitlines()
    assert out[0] == ("EV-h: NOT RE-CHECKED: cut short by the time limit of 12 s (the re-run and all it started "
                      "were killed)"), out
    assert out[-1] == "0 of 1 records hold, 1 not re-checked (time limit 12 s)"
    assert 12 <= took < 60
    assert pids.exists(), "the command never started (a machine too busy to import cageverify in 12 s?)"
    deadline_t = time.time() + 10
    while any(_alive(int(p)) for p in pids.read_text().split()) and time.time() < deadline_t:
        time.sleep(0.1)
    assert not any(_alive(int(p)) for p in pids.read_text().split()), "a process of the re-run outlived it"


@pytest.mark.parametrize("value", ["0", "-5", "nan", "inf"])
def test_a_time_limit_that_is_no_duration_is_bad_input(root: Path, value: str) -> None:
    put(root, "EV-a", recorded("EV-a", "python", "mark.py"))
    res = invoke("report", "recheck", "--evidence", "ev", "--time-limit", value)
    assert res.exit_code == 2 and "--time-limit" in res.stderr, res.output


# ====================================================================== evidence folders


CASE = """schema = 1
title = "a small case"

[[evidence]]
id = "EV-a"
kind = "tests"
text = "suite a"

[[goal]]
id = "G0"
text = "the system is fine"
supported_by = ["Sn-a"]

[[solution]]
id = "Sn-a"
text = "suite a"
evidence = ["EV-a"]
"""


@pytest.mark.parametrize("command", ["recheck", "check", "build"])
@pytest.mark.parametrize(("setup", "problem"), [("absent", "no such folder"), ("empty", "holds no evidence records"),
                                                ("a file", "not a folder")])
def test_a_missing_or_empty_evidence_folder_is_bad_input(root: Path, command: str, setup: str, problem: str) -> None:
    """Pins: `recheck --evidence /nope` said "0 of 0 records hold" (exit 0), and `report check
    --evidence /nope` exited 0."""
    (root / "case.toml").write_text(CASE)
    if setup == "empty":
        (root / "ev").mkdir()
        (root / "ev" / "notes.txt").write_text("no records here\n")
    elif setup == "a file":
        (root / "ev").write_text("")
    args = {"recheck": [], "check": ["--case", "case.toml"], "build": ["--case", "case.toml", "-o", "out.pdf"]}
    res = invoke("report", command, "--evidence", "ev", *args[command])
    assert res.exit_code == 2, res.output
    assert err_lines(res) == [f"error: ev: --evidence: {problem}" + (" (*.json)" if setup == "empty" else "")]
    assert not (root / "out.pdf").exists()


# ====================================================================== ONNX cards


def _swapped_model(folder: Path) -> Path:
    """acc_linear's card beside a model of the same signature whose weights are negated:
    the same card, another controller."""
    import onnx
    from onnx import numpy_helper

    model = onnx.load(str(EXAMPLES / "acc_linear.onnx"))
    for i, init in enumerate(model.graph.initializer):
        if init.name == "W":
            model.graph.initializer[i].CopyFrom(numpy_helper.from_array(-numpy_helper.to_array(init), "W"))
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "acc_linear.onnx").write_bytes(model.SerializeToString())
    shutil.copy(EXAMPLES / "acc_linear.card.toml", folder)
    return folder / "acc_linear.card.toml"


def test_a_swapped_model_is_refused_naming_the_card_and_the_pin(tmp_path: Path) -> None:
    """Pins: a card carried no hash of its model, so a swapped .onnx was accepted silently."""
    import hashlib

    from cageverify.onnx_policy import OnnxCardError, load_onnx_policy

    card = _swapped_model(tmp_path)
    actual = hashlib.sha256((tmp_path / "acc_linear.onnx").read_bytes()).hexdigest()
    expected = hashlib.sha256((EXAMPLES / "acc_linear.onnx").read_bytes()).hexdigest()
    with pytest.raises(OnnxCardError) as err:
        load_onnx_policy(card)
    line = one_line(err.value, card)
    assert err.value.field == "model_sha256"
    assert f"expected {expected[:16]}..., but acc_linear.onnx has {actual[:16]}..." in line
    load_onnx_policy(EXAMPLES / "acc_linear.card.toml")  # the pinned one still loads


@pytest.mark.parametrize(("edit", "problem"), [
    (lambda t: "".join(ln for ln in t.splitlines(keepends=True) if not ln.startswith("model_sha256")),
     "missing: a card pins its model by SHA-256"),
    (lambda t: t.replace('model_sha256 = "488bd47f', 'model_sha256 = "488BD47F'), "64 lower-case hex digits"),
    (lambda t: t.replace('model_sha256 = "', 'model_sha256 = "x'), "64 lower-case hex digits"),
    (lambda t: t.replace('model_sha256 = "488bd47fcbf568e6124ab60e6a1b520c8bc92bb8fe9a4d122e7a340c794d38a7"',
                         "model_sha256 = 7"), "must be a non-empty string"),
], ids=["missing", "upper case", "not hex", "not a string"])
def test_a_card_without_a_valid_pin_is_refused(tmp_path: Path, edit: Callable[[str], str], problem: str) -> None:
    """Pins: a card without model_sha256 was accepted (no pin at all)."""
    from cageverify.onnx_policy import OnnxCardError, load_onnx_policy

    shutil.copy(EXAMPLES / "acc_linear.onnx", tmp_path)
    card = tmp_path / "acc_linear.card.toml"
    card.write_text(edit((EXAMPLES / "acc_linear.card.toml").read_text()))
    with pytest.raises(OnnxCardError) as err:
        load_onnx_policy(card)
    assert err.value.field == "model_sha256" and problem in one_line(err.value, card)


@pytest.mark.parametrize("which", ["card", "model"])
def test_a_fifo_card_or_model_is_refused_not_waited_on(tmp_path: Path, which: str) -> None:
    """Pins: a FIFO named as the card or as its model blocked the loader forever."""
    from cageverify.onnx_policy import OnnxCardError, OnnxModelError, load_onnx_policy

    card = tmp_path / "acc_linear.card.toml"
    if which == "card":
        os.mkfifo(card)
    else:
        shutil.copy(EXAMPLES / "acc_linear.card.toml", card)
        os.mkfifo(tmp_path / "acc_linear.onnx")
    with deadline(20), pytest.raises((OnnxCardError, OnnxModelError)) as err:
        load_onnx_policy(card)
    assert "not a regular file" in err.value.line() and "\n" not in err.value.line()


@pytest.mark.slow
def test_evaluate_on_a_swapped_model_is_exit_2_and_one_line(tmp_path: Path) -> None:
    card = _swapped_model(tmp_path / "m")
    proc = run_cli("evaluate", "naturalistic", card, "--episodes", "1", "-j", "1", "-o", tmp_path / "o")
    lines = stderr_lines(proc)
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert f"{card}: model_sha256: expected " in lines[0] and "Traceback" not in proc.stderr


def test_every_card_in_the_repository_pins_its_model() -> None:
    import hashlib
    import subprocess

    from cageverify.onnx_policy import load_card

    tracked = subprocess.run(["git", "ls-files", "-z", "--", "*.card.toml"], cwd=ROOT, capture_output=True,
                             check=True).stdout.decode().split("\0")
    cards = [ROOT / p for p in tracked if p]
    assert EXAMPLES / "acc_linear.card.toml" in cards
    for p in cards:
        card, _ = load_card(p)
        assert card.model_sha256 == hashlib.sha256(card.model_path.read_bytes()).hexdigest(), p


# ====================================================================== readers of records, policies, metrics


def _hostile_json() -> list[tuple[str, Callable[[Path], None], str]]:
    def text(t: str | bytes) -> Callable[[Path], None]:
        return lambda p: p.write_bytes(t.encode() if isinstance(t, str) else t)

    return [
        ("empty", text(""), ""),
        ("garbage", text(bytes(range(256)) * 8), "not"),
        ("deep nesting", text("[" * 100_000 + "]" * 100_000), "nested"),
        ("NaN", text('{"a": NaN}'), "non-finite"),
        ("infinite float", text('{"a": 1e999999}'), "overflows"),
        ("5000-digit integer", text('{"a": ' + "9" * 5000 + "}"), "digits"),
        ("folder", lambda p: p.mkdir(), "is a folder"),
        ("dangling link", lambda p: p.symlink_to(p.parent / "gone"), "dangling symbolic link"),
        ("fifo", lambda p: os.mkfifo(p), "not a regular file"),
        ("huge", lambda p: open(p, "wb").truncate(300 * 2**20), "accepted here"),
    ]


def _readers(tmp: Path) -> dict[str, tuple[Path, Callable[[], object]]]:
    """name -> (the file a reader reads, the call that reads it)."""
    from cageverify import records
    from cageverify.train.export import load_policy

    (tmp / "run").mkdir(parents=True, exist_ok=True)
    (tmp / "policy").mkdir(parents=True, exist_ok=True)
    return {
        "evidence record": (tmp / "EV-x.json", lambda: ev.load(tmp / "EV-x.json")),
        "digest list": (tmp / "digests.json", lambda: ev.read_digests(tmp / "digests.json")),
        "policy card": (tmp / "policy" / "policy.json", lambda: load_policy(tmp / "policy")),
        "training metrics": (tmp / "run" / "metrics.jsonl",
                             lambda: records.train(tmp / "ev", tmp / "run", ROOT / "training" / "ddpg_sc.toml",
                                                   command=["cageverify", "train"])),
    }


@pytest.mark.parametrize("reader", ["evidence record", "digest list", "policy card", "training metrics"])
@pytest.mark.parametrize("case", range(len(_hostile_json())), ids=[c[0] for c in _hostile_json()])
def test_readers_refuse_hostile_files_in_one_line_and_seconds(tmp_path: Path, reader: str, case: int) -> None:
    """Pins: these readers blocked on a FIFO, raised RecursionError on deep nesting and read
    files of any size (evidence.load, read_digests, export.load_policy, records.train)."""
    name, make, problem = _hostile_json()[case]
    path, read = _readers(tmp_path)[reader]
    make(path)
    t = time.perf_counter()
    with deadline(30), pytest.raises(InputError) as err:
        read()
    assert time.perf_counter() - t < 30
    line = err.value.line()
    assert "\n" not in line and err.value.source == str(path), line
    if not (reader == "training metrics" and name in ("NaN", "infinite float")):  # JSON lines allow NaN: a bad row
        assert problem in line, line


def test_a_fifo_artefact_is_refused_when_a_record_is_weighed(root: Path) -> None:
    """Pins: hashing a record's artefact opened a FIFO for reading and blocked report check."""
    (root / "out.txt").write_text("made\n")
    rec = ev.make(id="EV-a", kind="tests", command=["cageverify", "rss"], verdict="pass", root=root,
                  artefacts=["out.txt"], packages=(), code=CODE)
    (root / "out.txt").unlink()
    os.mkfifo(root / "out.txt")
    with deadline(20), pytest.raises(ev.EvidenceError, match=r"out.txt: is not a regular file"):
        ev.status(rec, root)


@pytest.mark.parametrize(("edit", "field"), [
    ({"hidden": 10**9}, "hidden"), ({"hidden": True}, "hidden"), ({"lstm_units": "16"}, "lstm_units"),
    ({"window": 0}, "window"), ({"architecture": "transformer"}, "architecture"),
    ({"observation_scale": 3}, "observation_scale"),
], ids=["huge hidden", "bool hidden", "string units", "zero window", "architecture", "scale not a list"])
def test_a_policy_card_cannot_ask_for_a_network_its_weights_do_not_hold(tmp_path: Path, edit: dict[str, object],
                                                                        field: str) -> None:
    """Pins: policy.json's sizes were used as given (hidden = 1e9 asked for 16 GB)."""
    import json

    from cageverify.train.export import PolicyError, load_policy

    src = ROOT / "training" / "runs" / "shallow_ddpg" / "seed0" / "policy"
    shutil.copytree(src, tmp_path / "policy")
    card = json.loads((src / "policy.json").read_text())
    (tmp_path / "policy" / "policy.json").write_text(json.dumps({**card, **edit}))
    with pytest.raises(PolicyError) as err:
        load_policy(tmp_path / "policy")
    assert err.value.field == field, err.value.line()


def test_a_policy_whose_card_sizes_differ_from_its_weights_is_refused_before_it_is_built(tmp_path: Path) -> None:
    import json

    from cageverify.train.export import PolicyError, load_policy

    src = ROOT / "training" / "runs" / "shallow_ddpg" / "seed0" / "policy"
    shutil.copytree(src, tmp_path / "policy")
    card = json.loads((src / "policy.json").read_text())
    (tmp_path / "policy" / "policy.json").write_text(json.dumps({**card, "hidden": 4000}))
    with pytest.raises(PolicyError, match=r"policy.pt: ff.0.weight: is \[50, 4\], but the card's architecture "
                                          r"needs \[4000, 4\]"):
        load_policy(tmp_path / "policy")
