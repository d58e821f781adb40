"""A2C (cageverify.train.a2c): returns by hand, learning a 1-D task, determinism, the follower and its export."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from cageverify.sim.rollout import rollout
from cageverify.train import a2c
from cageverify.train.a2c import (
    A2C,
    MLP,
    A2CConfig,
    FollowerConfig,
    RolloutBuffer,
    advantages,
    train_follower,
)
from cageverify.train.config import ConfigError
from cageverify.train.export import load_policy
from cageverify.train.results import TEST_SEED0

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "training" / "baselines" / "a2c" / "seed0"

#: a few hundred env steps of the follower: enough for resets, updates and export
TINY = FollowerConfig(num_envs=2, episode_steps=150, total_env_steps=1200, a2c=A2CConfig(n_steps=8))


def _metrics(run: Path) -> list[dict[str, Any]]:
    return [{k: v for k, v in json.loads(line).items() if k != "charts/wall_s"}
            for line in (run / "metrics.jsonl").read_text().splitlines()]


# ---------------------------------------------------------------- the returns, by hand


def test_n_step_returns_by_hand() -> None:
    """gamma = 0.5, rewards 1, 2, 3, V(s_3) = 4, V = 0 elsewhere: R = 3.25, 4.5, 5 (A2C's n-step return)."""
    r = np.array([[1.0], [2.0], [3.0]])
    v = np.zeros((3, 1))
    nv = np.array([[0.0], [0.0], [4.0]])
    no = np.zeros((3, 1), dtype=bool)
    np.testing.assert_allclose(advantages(r, v, nv, no, no, 0.5, 1.0)[:, 0], [3.25, 4.5, 5.0])
    # a time limit at t = 1 bootstraps from V(final obs of that episode) = 10 and cuts the chain there
    nv_cut = np.array([[0.0], [10.0], [4.0]])
    done = np.array([[False], [True], [False]])
    np.testing.assert_allclose(advantages(r, v, nv_cut, no, done, 0.5, 1.0)[:, 0], [4.5, 7.0, 5.0])
    # a terminal state at t = 1 (a collision) bootstraps from 0
    np.testing.assert_allclose(advantages(r, v, nv_cut, done, done, 0.5, 1.0)[:, 0], [2.0, 2.0, 5.0])
    # the advantage is the return minus the baseline V(s_t) (V = 1 at s_0..s_2, V(s_3) = 4)
    v2 = np.array([[1.0], [1.0], [1.0]])
    nv2 = np.array([[1.0], [1.0], [4.0]])
    np.testing.assert_allclose(advantages(r, v2, nv2, no, no, 0.5, 1.0)[:, 0], [2.25, 3.5, 4.0])
    # gae_lambda = 0: one-step TD errors r_t + gamma V(s_{t+1}) - V(s_t)
    np.testing.assert_allclose(advantages(r, v2, nv2, no, no, 0.5, 0.0)[:, 0], [0.5, 1.5, 4.0])


# ---------------------------------------------------------------- learning a trivial task


def _toy(seed: int, updates: int) -> tuple[float, float, float]:
    """One-step episodes: observe x in [-1, 1], reward -(a - 0.6 x)^2. Returns (error before,
    error after, sigma after), error = mean (mu(x) - 0.6 x)^2 on a grid."""
    cfg = A2CConfig(n_steps=4, lr=3e-3, optimizer="adam", init_log_std=-1.0)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        agent = A2C(cfg, MLP((1.0,), 16, 1, squash=True), MLP((1.0,), 16, 1), noise_seed=seed)
    rng = np.random.default_rng(seed)
    grid = np.linspace(-1, 1, 41, dtype=np.float32)[:, None]

    def err() -> float:
        return float(np.mean((agent.mean(grid) - 0.6 * grid[:, 0]) ** 2))

    before = err()
    n = 32
    yes = np.ones(n, dtype=bool)
    with a2c.single_thread():
        for _ in range(updates):
            buf = RolloutBuffer()
            for _ in range(cfg.n_steps):
                x = rng.uniform(-1, 1, (n, 1)).astype(np.float32)
                raw, act = agent.sample(x)
                buf.add(x, raw, -(act - 0.6 * x[:, 0]) ** 2, x, yes, yes, yes)
            agent.update(buf.take())
    return before, err(), agent.std


def test_a2c_learns_a_one_dimensional_task() -> None:
    before, after, std = _toy(0, 400)
    assert before > 0.05  # the initial policy is far from the target (mu ~ 0)
    assert after < 0.1 * before, (before, after)
    assert std < np.exp(-1.0)  # it became more certain of itself


def test_same_seed_same_learner_another_seed_differs() -> None:
    assert _toy(3, 20) == _toy(3, 20)
    assert _toy(3, 20) != _toy(4, 20)


def test_torch_threads_are_restored() -> None:
    before = torch.get_num_threads()
    with a2c.single_thread():
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == before


# ---------------------------------------------------------------- the follower


def test_follower_run_is_deterministic_and_exports(tmp_path: Path) -> None:
    train_follower(TINY, tmp_path / "a", seed=0)
    train_follower(TINY, tmp_path / "b", seed=0)
    train_follower(TINY, tmp_path / "c", seed=1)
    rows = _metrics(tmp_path / "a")
    assert rows, "episodes finished and were logged"
    assert rows == _metrics(tmp_path / "b")
    assert rows != _metrics(tmp_path / "c")
    assert all(r["charts/episode_length"] <= 150 for r in rows)
    cards = [json.loads((tmp_path / r / "policy" / "policy.json").read_text()) for r in "abc"]
    assert cards[0]["weights_sha256"] == cards[1]["weights_sha256"] != cards[2]["weights_sha256"]
    card = cards[0]
    assert card["algorithm"] == "a2c"
    assert card["config"] == json.loads((tmp_path / "a" / "config.json").read_text())
    assert card["config"]["seed"] == 0 and card["config"]["a2c"]["n_steps"] == 8
    policy = load_policy(tmp_path / "a" / "policy")
    out = rollout(policy, seeds=[5], cage_enabled=False, config=None)
    assert out[0].steps > 0 and np.isfinite(out[0].episode_return)


def test_the_deep_actor_trains_and_exports_too(tmp_path: Path) -> None:
    folder = train_follower(replace(TINY, architecture="deep", total_env_steps=400), tmp_path, seed=0)
    policy = load_policy(folder)
    assert policy.window_len == 8
    assert policy(np.array([[25.0, 0.0, 0.0, 2.0]], dtype=np.float32)).shape == (1,)


def test_config_file(tmp_path: Path) -> None:
    cfg = a2c.load_config(ROOT / "training" / "a2c.toml")
    assert cfg.name == "a2c" and not cfg.cage
    assert cfg == a2c.load_config(ROOT / "training" / "a2c.toml", total_env_steps=None)
    assert a2c.load_config(ROOT / "training" / "a2c.toml", total_env_steps=5).total_env_steps == 5
    bad = {"unknown.toml": ('wheels = 4\n', "wheels"),
           "type.toml": ('num_envs = "many"\n', "num_envs"),
           "nested.toml": ('[a2c]\nlearning_rate = 1e-3\n', "a2c.learning_rate"),
           "nested_type.toml": ('[a2c]\nn_steps = 2.5\n', "a2c.n_steps"),
           "value.toml": ('[a2c]\ngamma = 1.5\n', "gamma")}
    for name, (text, where) in bad.items():
        p = tmp_path / name
        p.write_text(text)
        with pytest.raises(ConfigError, match=where.replace(".", r"\.")):
            a2c.load_config(p)


# ---------------------------------------------------------------- the shipped follower


def test_shipped_a2c_follower_loads_and_drives() -> None:
    policy = load_policy(SHIPPED / "policy")
    card = json.loads((SHIPPED / "policy" / "policy.json").read_text())
    assert card["algorithm"] == "a2c"
    assert card["config"] == json.loads((SHIPPED / "config.json").read_text())
    (row,) = rollout(policy, seeds=[TEST_SEED0], cage_enabled=False)
    assert row.steps == 7500 and not row.collided  # a whole five-minute test episode
    assert 1.5 < row.mean_th_s < 2.5, row.mean_th_s
    # the ONNX file is the same actor
    import onnxruntime as ort

    obs = np.random.default_rng(1).uniform([5, -2, -4, 0.5], [40, 2, 4, 6], (4, 4)).astype(np.float32)
    policy.reset()
    ours = policy(obs)
    sess = ort.InferenceSession(str(SHIPPED / "policy" / "policy.onnx"))
    theirs = sess.run(None, {"obs": np.repeat(obs[:, None, :], int(card["window"]), axis=1)})[0][:, -1]
    np.testing.assert_allclose(ours, theirs, atol=1e-5)


@pytest.mark.parametrize(("line", "field"), [
    ("hidden = 1_000_000_000", "hidden"), ("num_envs = 100000", "num_envs"),
    ("total_env_steps = 1_000_000_000_000", "total_env_steps"), ('name = "../../outside"', "name"),
    ("[a2c]\nn_steps = 10_000_000", "a2c.n_steps"),
])
def test_a_follower_config_asking_for_too_much_is_refused_naming_the_field(
        tmp_path: Path, line: str, field: str) -> None:
    """Sizes that would ask for many GB (or a name that climbs out of the run folder) are one
    ConfigError on the field, before anything is allocated."""
    from cageverify.train.a2c import load_config
    from cageverify.train.config import ConfigError

    p = tmp_path / "cfg.toml"
    p.write_text(line + "\n")
    with pytest.raises(ConfigError) as info:
        load_config(p)
    assert info.value.field == field, info.value.line()


def test_the_shipped_follower_config_is_within_the_limits() -> None:
    from cageverify.train.a2c import load_config

    load_config(ROOT / "training" / "a2c.toml")
