"""Output sets written as a whole or not at all, output folders locked, no orphaned workers (issue 14).

* a figure killed while matplotlib renders it leaves the old image, never an empty or half one;
* a second cageverify run into a folder in use is one line and exit 2, naming the holder's pid;
* worker processes of a campaign die with their parent, even when it is SIGKILLed;
* a campaign's shard result never names files that are not there, and a hostile campaign
  folder (a FIFO, a manifest of the wrong shape) is one line, never a hang or a traceback;
* training configs are range-checked: one line naming the file and the field.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from cageverify import shards
from cageverify.errors import InputError
from cageverify.train import config as cfgmod
from tests.conftest import REPO, run_cli, stderr_lines

PY = sys.executable

# ---------------------------------------------------------------- figures


def _savefig_dies_midway(action: str) -> Any:
    """A Figure.savefig that writes the start of an image to its target, then fails (``raise``)
    or is killed (``kill``): what a SIGKILL during rendering leaves behind."""

    def savefig(self: Any, fname: Any, *args: Any, **kwargs: Any) -> None:
        if hasattr(fname, "write"):
            fname.write(b"\x89PNG\r\n")
        else:
            Path(fname).write_bytes(b"\x89PNG\r\n")
        if action == "kill":
            os.kill(os.getpid(), signal.SIGKILL)
        raise RuntimeError("killed while rendering")

    return savefig


@pytest.mark.parametrize("old", [b"the previous image", None], ids=["replaces", "new"])
@pytest.mark.parametrize("which", ["plot_spec", "plot_reward"])
def test_a_figure_that_fails_while_rendering_leaves_the_old_file(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, which: str, old: bytes | None) -> None:
    import matplotlib.figure

    from cageverify.plot import plot_spec
    from cageverify.spec import resolve
    from cageverify.train.plots import plot_reward

    out = tmp_path / "fig.png"
    if old is not None:
        out.write_bytes(old)
    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", _savefig_dies_midway("raise"))
    with pytest.raises(RuntimeError, match="killed while rendering"):
        if which == "plot_spec":
            plot_spec(resolve(None), out, check_jumps=False)
        else:
            plot_reward(out)
    if old is None:
        assert not out.exists(), "no half-written image"
    else:
        assert out.read_bytes() == old, "the old image is untouched"
    assert sorted(p.name for p in tmp_path.iterdir()) == (["fig.png"] if old else []), "no temporary file left"


def test_plot_killed_during_savefig_leaves_the_old_png(tmp_path: Path) -> None:
    out = tmp_path / "cages.png"
    out.write_bytes(b"the previous image")
    script = textwrap.dedent(f"""
        import matplotlib.figure, sys
        sys.path.insert(0, {str(REPO)!r})
        from tests.test_atomic_outputs import _savefig_dies_midway
        from cageverify.plot import plot_spec
        from cageverify.spec import resolve
        matplotlib.figure.Figure.savefig = _savefig_dies_midway("kill")
        plot_spec(resolve(None), {str(out)!r}, check_jumps=False)
    """)
    proc = subprocess.run([PY, "-c", script], capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    assert out.read_bytes() == b"the previous image"


def test_rendering_to_memory_first_writes_the_same_png(tmp_path: Path) -> None:
    """The committed figures stay what they were: the bytes are those matplotlib writes to a path
    (PNG only: SVG and PDF carry the time they were made)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cageverify.plot import save_figure

    def figure() -> Any:
        fig, ax = plt.subplots(figsize=(3, 2))
        ax.plot([0, 1, 2], [1, 0, 2])
        return fig

    direct = tmp_path / "direct.png"
    fig = figure()
    fig.tight_layout()  # as save_figure does
    fig.savefig(direct, dpi=120, metadata={"Software": None})
    plt.close(fig)
    assert save_figure(figure(), tmp_path / "atomic.png").read_bytes() == direct.read_bytes()


# ---------------------------------------------------------------- folders in use

HOLDER = textwrap.dedent("""
    import sys
    from cageverify.io import folder_lock
    with folder_lock(sys.argv[1]):
        print("held", flush=True)
        sys.stdin.read()
""")


@pytest.fixture
def held(tmp_path: Path) -> Iterator[tuple[Path, int]]:
    """An output folder locked by another process (another cageverify run), and its pid."""
    folder = tmp_path / "out"
    proc = subprocess.Popen([PY, "-c", HOLDER, str(folder)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            text=True)
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "held"
        yield folder, proc.pid
    finally:
        proc.kill()
        proc.wait()


TINY_TRAIN = ('name = "lock"\nepisodes = 1\nnum_envs = 1\nepisode_steps = 50\nwarmup_steps = 10\n'
              'replay_size = 1000\n')


@pytest.mark.parametrize("args", [
    ["evaluate", "naturalistic", "idm", "--episodes", "1", "--shard-size", "1", "-j", "1", "--no-traces"],
    ["evaluate", "ncap", "idm", "-j", "1"],
    ["evaluate", "adversarial", "idm", "--adversaries", "1", "--episodes", "1", "--episode-steps", "10",
     "--ranges", "training", "-j", "1"],
    ["train", "TINY"],
], ids=["naturalistic", "ncap", "adversarial", "train"])
def test_a_second_run_into_a_folder_in_use_is_one_line_and_exit_2(
        args: list[str], held: tuple[Path, int], tmp_path: Path) -> None:
    folder, pid = held
    if "TINY" in args:
        cfg = tmp_path / "tiny.toml"
        cfg.write_text(TINY_TRAIN)
        args = [str(cfg) if a == "TINY" else a for a in args]
    proc = run_cli(*args, "-o", folder, timeout_s=300)
    lines = stderr_lines(proc)
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert f"in use by another cageverify run (pid {pid})" in lines[0] and str(folder) in lines[0]
    assert "Traceback" not in proc.stderr
    assert sorted(p.name for p in folder.iterdir()) == [".cageverify.lock"], "nothing written into it"


CALLS: list[str] = []


def files_task(params: dict[str, Any], work: Path) -> dict[str, Any]:
    """A shard leaving two files, one in a subfolder."""
    CALLS.append(params["name"])
    (work / "sub").mkdir()
    (work / "sub" / "a.txt").write_text(params["name"])
    (work / "b.txt").write_text(str(params["x"]))
    return {"name": params["name"], "x": params["x"]}


def _plan(n: int, x: int = 1) -> list[shards.Shard]:
    return [shards.Shard(f"s{i}", "tests.test_atomic_outputs:files_task", {"name": f"s{i}", "x": x + i})
            for i in range(n)]


def test_a_campaign_into_a_folder_in_use_is_refused(held: tuple[Path, int]) -> None:
    folder, pid = held
    with pytest.raises(InputError, match=rf"in use by another cageverify run \(pid {pid}\)"):
        shards.run(_plan(1), folder)
    assert not (folder / "campaign.json").exists()


def test_the_lock_is_reentrant_in_one_process_and_released_after(tmp_path: Path) -> None:
    with shards.locked(tmp_path, "--out"):  # what the CLI holds around a whole campaign
        assert [r["x"] for r in shards.run(_plan(2), tmp_path)] == [1, 2]
    probe = subprocess.run([PY, "-c", "import sys\nfrom cageverify.io import folder_lock\n"
                                      "with folder_lock(sys.argv[1]): print('ok')", str(tmp_path)],
                           capture_output=True, text=True, timeout=60, check=False)
    assert probe.stdout.strip() == "ok", probe.stderr


# (that workers die with their parent, even by SIGKILL, is a system test: tests/system/test_processes.py)


# ---------------------------------------------------------------- campaign folders as a whole


def _consistent(out: Path) -> None:
    """Every shard result names files that are all there."""
    for marker in sorted((out / "shards").glob("*.json")):
        doc = json.loads(marker.read_text())
        missing = [rel for rel in doc["files"] if not (out / doc["key"] / rel).is_file()]
        assert not missing, f"{marker.name} names files that are not there: {missing}"


def test_a_shard_rerun_that_dies_while_storing_leaves_no_result_naming_missing_files(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    shards.run(_plan(2), tmp_path)
    for marker in (tmp_path / "shards").glob("*.json"):  # results of older code: both shards run again
        doc = json.loads(marker.read_text())
        marker.write_text(json.dumps({**doc, "digest": "0" * 64}))
    calls = []
    real_write = shards.atomic_write_bytes

    def dies_on_second_file(path: Path, data: bytes) -> None:
        calls.append(path)
        if len(calls) == 2:
            raise OSError(28, "No space left on device")
        real_write(path, data)

    monkeypatch.setattr(shards, "atomic_write_bytes", dies_on_second_file)
    with pytest.raises(OSError, match="No space left"):
        shards.run(_plan(2), tmp_path)
    _consistent(tmp_path)
    monkeypatch.undo()
    CALLS.clear()
    assert [r["x"] for r in shards.run(_plan(2), tmp_path)] == [1, 2]
    assert CALLS == ["s0", "s1"], "a shard that did not finish is run again"
    _consistent(tmp_path)
    assert not list(tmp_path.glob(".*staging")), "no staging folder left"
    assert (tmp_path / "s0" / "sub" / "a.txt").read_text() == "s0"
    assert oct((tmp_path / "s0").stat().st_mode & 0o777) == oct((tmp_path / "shards").stat().st_mode & 0o777)


def _run_in_subprocess(out: Path, timeout_s: float = 60) -> subprocess.CompletedProcess[str]:
    script = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(REPO)!r})
        from cageverify import shards
        from cageverify.errors import InputError
        from tests.test_atomic_outputs import _plan
        try:
            print([r["x"] for r in shards.run(_plan(2), {str(out)!r})])
        except InputError as e:
            print("error:", e)
            sys.exit(2)
    """)
    return subprocess.run([PY, "-c", script], capture_output=True, text=True, timeout=timeout_s, check=False,
                          cwd=REPO)


def test_a_fifo_for_a_shard_result_is_run_again_not_a_hang(tmp_path: Path) -> None:
    shards.run(_plan(2), tmp_path)
    marker = tmp_path / "shards" / "s1.json"
    marker.unlink()
    os.mkfifo(marker)
    proc = _run_in_subprocess(tmp_path)
    assert proc.returncode == 0 and proc.stdout.strip() == "[1, 2]", proc.stderr
    assert marker.is_file() and json.loads(marker.read_text())["result"]["x"] == 2


@pytest.mark.parametrize(("manifest", "needle"), [
    ("[]", "campaign.json: shards: not a campaign manifest"),
    ('{"shards": [1]}', "campaign.json: shards[0]: not a shard entry"),
    ('{"shards": ' + "[" * 100_000 + "]" * 100_000 + "}", "nested more than"),  # a RecursionError before
    ("FIFO", "not a regular file"),
])
def test_a_malformed_manifest_is_one_line(tmp_path: Path, manifest: str, needle: str) -> None:
    if manifest == "FIFO":
        os.mkfifo(tmp_path / "campaign.json")
    else:
        (tmp_path / "campaign.json").write_text(manifest)
    proc = _run_in_subprocess(tmp_path)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert len(proc.stdout.strip().splitlines()) == 1 and needle in proc.stdout, proc.stdout


@pytest.mark.parametrize("text", ["[1]", "null", '{"digest": 3}', "{"])
def test_a_malformed_shard_result_is_run_again(tmp_path: Path, text: str) -> None:
    shards.run(_plan(2), tmp_path)
    (tmp_path / "shards" / "s0.json").write_text(text)
    CALLS.clear()
    assert [r["x"] for r in shards.run(_plan(2), tmp_path)] == [1, 2]
    assert CALLS == ["s0"]


# ---------------------------------------------------------------- training configs

BAD_CONFIG = [
    # (TOML line, field, problem)
    ("actor_lr = nan", "actor_lr", "must be a finite number in (0, 1], got nan"),
    ("actor_lr = -1e-4", "actor_lr", "must be a finite number in (0, 1], got -0.0001"),
    ("actor_lr = 0", "actor_lr", "got 0.0"),
    ("critic_lr = inf", "critic_lr", "got inf"),
    ("critic_lr = 1e999", "critic_lr", "got inf"),
    ("critic_lr = 3.0", "critic_lr", "(0, 1]"),
    ("gamma = nan", "gamma", "got nan"),
    ("gamma = 1.5", "gamma", "(0, 1]"),
    ("tau = -inf", "tau", "got -inf"),
    ("noise_scale = -1.0", "noise_scale", "must be a finite number >= 0"),
    ("noise_scale = nan", "noise_scale", "got nan"),
    ("noise_decay = 0", "noise_decay", "(0, 1]"),
    ("max_grad_norm = 0", "max_grad_norm", "must be a finite number > 0"),
    ("max_grad_norm = inf", "max_grad_norm", "got inf"),
    ("ou_mu = nan", "ou_mu", "in [-1, 1]"),
    ("ou_theta = 3.0", "ou_theta", "in [0, 1]"),
    ("ou_sigma = -0.2", "ou_sigma", ">= 0"),
    ("warmup_steps = -1", "warmup_steps", "must be at least 0, got -1"),
    ("seed = -3", "seed", "must be at least 0"),
    ("seed = 1_000_000_000_000", "seed", "at most 2**32 - 1"),
    ("batch_size = 0", "batch_size", "must be at least 1, got 0"),
    ("batch_size = 1_000_000", "batch_size", "must be at most 512 (Table 1: 64)"),
    ("replay_size = 1_000_000_000_000", "replay_size", "must be at most 10,000,000 (Table 1: 1e6), got 1e+12"),
    ("hidden = 1_000_000_000", "hidden", "must be at most 256"),
    ("lstm_units = 1_000_000_000", "lstm_units", "must be at most 256"),
    ("seq_len = 100_000", "seq_len", "must be at most 64"),
    ("episodes = 1_000_000_000", "episodes", "must be at most 100,000"),
    ("num_envs = 1_000_000", "num_envs", "must be at most 256"),
    ("episode_steps = 1_000_000_000", "episode_steps", "must be at most 90,000"),
    ("env_steps_per_update = 0", "env_steps_per_update", "at least 1"),
    ("warmup_steps = 100_000_000_000_000", "warmup_steps", "must be at most"),
    ('name = "../../outside"', "name", "cannot name a file"),
    ('name = "a\\u001b[31mred"', "name", "cannot name a file"),
    ('architecture = "wide"', "architecture", "must be 'deep' or 'shallow'"),
    ("replay_size = " + "9" * 5000, None, "not valid TOML: Exceeds the limit (4300 digits)"),
    ("hidden = " + "[" * 100_000 + "]" * 100_000, None, "nested more than"),  # a RecursionError before
]


@pytest.mark.parametrize(("line", "field", "problem"), BAD_CONFIG, ids=[b[0][:40] for b in BAD_CONFIG])
def test_an_out_of_range_config_is_one_error_naming_file_and_field(
        tmp_path: Path, line: str, field: str | None, problem: str) -> None:
    cfg = tmp_path / "cfg.toml"
    cfg.write_text(line + "\n")
    with pytest.raises(cfgmod.ConfigError) as err:
        cfgmod.load(cfg)
    assert err.value.source == str(cfg) and err.value.field == field
    assert problem in err.value.problem
    assert len(str(err.value).splitlines()) == 1 and len(str(err.value)) < 300


@pytest.mark.parametrize(("line", "needle"), [
    ("actor_lr = nan", "cfg.toml: actor_lr: must be a finite number in (0, 1], got nan"),
    ("warmup_steps = -5", "cfg.toml: warmup_steps: must be at least 0, got -5"),
    ("replay_size = 1_000_000_000_000", "cfg.toml: replay_size: must be at most 10,000,000"),
])
def test_train_refuses_an_out_of_range_config_in_one_line(tmp_path: Path, line: str, needle: str) -> None:
    cfg = tmp_path / "cfg.toml"
    cfg.write_text(line + "\n")
    proc = run_cli("train", cfg, "-o", tmp_path / "run")
    lines = stderr_lines(proc)
    assert proc.returncode == 2 and len(lines) == 1 and needle in lines[0], proc.stderr
    assert not (tmp_path / "run").exists()


def test_an_out_of_range_override_names_its_option(tmp_path: Path) -> None:
    cfg = tmp_path / "cfg.toml"
    cfg.write_text(TINY_TRAIN)
    with pytest.raises(cfgmod.ConfigError) as err:
        cfgmod.load(cfg, episodes=10**9)
    assert err.value.source is None and err.value.field == "--episodes" and "at most 100,000" in err.value.problem
    with pytest.raises(cfgmod.ConfigError, match="--seed: must be at least 0"):
        cfgmod.load(cfg, seed=-1)


def test_the_shipped_configs_and_the_papers_values_are_in_range() -> None:
    for p in sorted((REPO / "training").glob("*.toml")):
        if p.stem != "a2c":
            cfgmod.check_sizes(cfgmod.load(p))
    cfgmod.check_sizes(cfgmod.TrainConfig())
