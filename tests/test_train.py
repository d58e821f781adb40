"""The DDPG trainer: configs, smoke training of every model, determinism, exact resume, export."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from cageverify.train import config as cfgmod
from cageverify.train.config import TrainConfig
from cageverify.train.export import PolicyError, load_policy
from cageverify.train.replay import SequenceReplay
from cageverify.train.trainer import main
from tests.conftest import run_cli

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = sorted(p for p in (ROOT / "training").glob("*.toml") if p.stem != "a2c")  # a2c.toml: the A2C baseline (test_a2c.py)
CLI = str(Path(sys.executable).with_name("cageverify"))

#: a few thousand env steps: enough to exercise warm-up, updates, penalties and export
SMOKE = {"episodes": 4, "num_envs": 2, "episode_steps": 600, "warmup_steps": 300, "replay_size": 4000}


def _metrics(run: Path) -> list[dict[str, object]]:
    return [{k: v for k, v in json.loads(line).items() if k != "charts/wall_s"}
            for line in (run / "metrics.jsonl").read_text().splitlines()]


def test_the_five_paper_models_have_configs() -> None:
    assert {p.stem for p in CONFIGS} == {"ddpg", "ddpg_sc", "ddpg_sc_nopenalty", "shallow_ddpg", "shallow_ddpg_sc"}
    by = {p.stem: cfgmod.load(p) for p in CONFIGS}
    assert by["ddpg_sc"].cage and by["ddpg_sc"].cage_penalty
    assert by["ddpg_sc_nopenalty"].cage and not by["ddpg_sc_nopenalty"].cage_penalty
    assert not by["ddpg"].cage and not by["shallow_ddpg"].cage
    assert by["shallow_ddpg"].architecture == by["shallow_ddpg_sc"].architecture == "shallow"
    # Table 1 of the paper
    c = by["ddpg_sc"]
    assert (c.batch_size, c.hidden, c.lstm_units, c.gamma, c.actor_lr, c.critic_lr, c.replay_size, c.tau,
            c.noise_scale, c.max_grad_norm, c.noise_decay, c.ou_mu, c.ou_theta, c.ou_sigma) == \
        (64, 50, 16, 0.99, 1e-4, 1e-2, 1_000_000, 1e-3, 1.0, 0.5, 0.997, 0.0, 0.15, 0.2)


@pytest.mark.parametrize("path", CONFIGS, ids=[p.stem for p in CONFIGS])
def test_smoke_training_of_each_config(path: Path, tmp_path: Path) -> None:
    """A few thousand steps of every model: it learns (updates happen), logs and exports a policy that drives."""
    cfg = replace(cfgmod.load(path), **SMOKE)
    res = main(cfg, tmp_path)
    assert res.episodes == 4 and res.env_steps > 0 and res.updates > 0
    rows = _metrics(tmp_path)
    assert [r["episode"] for r in rows] == [0, 1, 2, 3]
    assert rows[1]["charts/noise_scale"] == pytest.approx(0.997)
    if not cfg.cage:
        assert all(r["cage/interventions"] == 0 for r in rows)
    policy = load_policy(tmp_path / "policy")
    from cageverify.sim.rollout import rollout

    out = rollout(policy, seeds=[5], spec=None)
    assert out[0].steps > 0


def test_same_seed_same_run_and_another_seed_differs(tmp_path: Path) -> None:
    cfg = TrainConfig(**SMOKE)
    main(cfg, tmp_path / "a")
    main(cfg, tmp_path / "b")
    main(replace(cfg, seed=1), tmp_path / "c")
    assert _metrics(tmp_path / "a") == _metrics(tmp_path / "b")
    assert _metrics(tmp_path / "a") != _metrics(tmp_path / "c")
    card = [json.loads((tmp_path / r / "policy" / "policy.json").read_text()) for r in "abc"]
    assert card[0]["weights_sha256"] == card[1]["weights_sha256"] != card[2]["weights_sha256"]


def test_killed_run_resumes_to_the_uninterrupted_result(tmp_path: Path) -> None:
    """SIGKILL the CLI mid-run, resume it: metrics and final weights equal an uninterrupted run."""
    cfg_file = tmp_path / "smoke.toml"
    cfg_file.write_text('name = "ddpg_sc"\nepisodes = 8\nnum_envs = 2\nepisode_steps = 400\n'
                        "warmup_steps = 200\nreplay_size = 4000\n")
    ref, run = tmp_path / "ref", tmp_path / "run"
    assert run_cli("train", cfg_file, "-o", ref, "--json", timeout_s=300).returncode == 0  # the reference run
    proc = subprocess.Popen([CLI, "train", str(cfg_file), "-o", str(run), "--json"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 120
    while not (run / "checkpoint.pt").exists() and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(0.3)  # somewhere inside a later round
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (run / "policy").exists(), "the run finished before the kill: make it longer"
    assert run_cli("train", cfg_file, "-o", run, "--resume", "--json", timeout_s=300).returncode == 0
    assert _metrics(run) == _metrics(ref)
    w = [json.loads((d / "policy" / "policy.json").read_text())["weights_sha256"] for d in (ref, run)]
    assert w[0] == w[1]


def test_export_card_onnx_and_tamper_detection(tmp_path: Path) -> None:
    main(TrainConfig(**SMOKE), tmp_path)
    folder = tmp_path / "policy"
    pol = load_policy(folder)
    card = json.loads((folder / "policy.json").read_text())
    assert card["window"] == 8 and card["architecture"] == "deep" and card["spec_sha256"]
    obs = np.random.default_rng(0).uniform([0, -3, -5, 0], [40, 3, 5, 10], (5, 4)).astype(np.float32)
    ours = pol(obs)
    import onnxruntime as ort

    sess = ort.InferenceSession(str(folder / "policy.onnx"))
    theirs = sess.run(None, {"obs": np.repeat(obs[:, None, :], 8, axis=1)})[0][:, -1]
    np.testing.assert_allclose(ours, theirs, atol=1e-6)
    # tampered weights are refused
    data = bytearray((folder / "policy.pt").read_bytes())
    data[-20] ^= 0xFF
    (folder / "policy.pt").write_bytes(bytes(data))
    with pytest.raises(PolicyError, match="weights_sha256"):
        load_policy(folder)


def test_replay_windows_never_cross_an_episode() -> None:
    rb = SequenceReplay(num_streams=2, capacity=200, seq_len=8)
    rng = np.random.default_rng(0)
    for t in range(150):  # episodes of 7 then 13 steps alternate on each stream
        ep = np.array([t // 10, t // 10 + 1000])
        rb.add(np.arange(2), np.full((2, 4), t, np.float32), np.zeros(2), np.zeros(2),
               np.full((2, 4), t + 1, np.float32), np.zeros(2, np.float32), ep)
    b = rb.sample(rng, 512)
    first = b.obs[:, 0, 0]
    assert np.all(np.diff(b.obs[:, :, 0], axis=1) == 1), "windows are consecutive steps"
    assert np.all(first // 10 == (first + 7) // 10), "a window stays inside one episode"


@pytest.mark.parametrize(("text", "field"), [
    ("nme = 1\n", "nme"),
    ('batch_size = "64"\n', "batch_size"),
    ("cage = 1\n", "cage"),
])
def test_bad_config_is_one_line_exit_2(tmp_path: Path, text: str, field: str) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    with pytest.raises(cfgmod.ConfigError) as err:
        cfgmod.load(bad)
    assert err.value.field == field
    r = run_cli("train", bad)
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    assert str(bad) in r.stderr and field in r.stderr


@pytest.mark.parametrize("text", ["", "\n# nothing\n", "episodes = 3\n"])
def test_a_config_without_a_name_is_refused_not_the_default_model(tmp_path: Path, text: str) -> None:
    """An empty or cut-off file used to train the default model for hours; a config names its model."""
    p = tmp_path / "cfg.toml"
    p.write_text(text)
    with pytest.raises(cfgmod.ConfigError) as err:
        cfgmod.load(p)
    assert err.value.field == "name" and "missing" in err.value.problem
