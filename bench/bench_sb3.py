"""Our DDPG+SC trainer against Stable-Baselines3's DDPG on the same task.

    pip install -c constraints.txt -e '.[bench]'     # stable-baselines3, bench only
    python bench/bench_sb3.py [--budget-s 600] [--eval-episodes 16]

Both learn the ddpg_sc task: the paper's cage (kuutti2021) wraps the env and
r_sc = -0.1 is paid on interventions, 5-minute episodes, Table 1 values where
SB3 has the knob (batch 64, gamma 0.99, tau 1e-3, buffer 1e6, OU noise
theta 0.15 sigma 0.2, one update of 64 per env step, learning rate 1e-4; SB3
uses one rate for actor and critic). SB3's DDPG has no LSTM actor, so it gets
the same feed-forward sizes (actor 3 x 50, critic 1 x 50).

Figures, all measured in this run, one core each:
* env-steps/s and samples learnt/s (batch x sequence length x updates per second);
* wall time until a policy meets the target quality: no collision and a mean
  TH within 2.0 +/- 0.05 s on ``--eval-episodes`` naturalistic test episodes
  with the cages disabled, checked after every round (ours) or every
  ``--eval-every`` steps (SB3). A run that does not get there within
  ``--budget-s`` gives a lower bound on the ratio, printed as such.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import tempfile
import time
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import torch

from cageverify.sim.env import make
from cageverify.sim.rollout import rollout
from cageverify.train import config as cfgmod
from cageverify.train.results import TEST_SEED0, table3

ROOT = Path(__file__).resolve().parents[1]


def meets_target(policy: object, episodes: int) -> tuple[bool, dict[str, float]]:
    t = table3(rollout(policy, seeds=[TEST_SEED0 + i for i in range(episodes)], cage_enabled=False))  # type: ignore[arg-type]
    return (t["collisions"] == 0 and abs(t["mean_th_s"] - 2.0) <= 0.05), t


class SB3Policy:
    """An SB3 actor as a batched policy for the naturalistic test."""

    def __init__(self, model: object) -> None:
        self.model = model

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        act, _ = self.model.predict(np.asarray(obs, np.float32), deterministic=True)  # type: ignore[attr-defined]
        return np.asarray(act, np.float64).reshape(-1)


def run_ours(budget_s: float, eval_episodes: int) -> dict[str, float | None]:
    from cageverify.train.trainer import main

    cfg = replace(cfgmod.load(ROOT / "training" / "ddpg_sc.toml"), episodes=10_000)
    out = Path(tempfile.mkdtemp(prefix="bench_ours_"))
    state: dict[str, float | None] = {"target_s": None}
    t0 = time.perf_counter()

    class Stop(Exception):
        pass

    from cageverify.train import trainer as tr

    def progress(done: int, total: int) -> None:
        # after every round: export-free check of the current actor
        learner_ckpt = torch.load(out / tr.CHECKPOINT, weights_only=False)
        from cageverify.train.export import LoadedPolicy
        from cageverify.train.nets import Actor

        actor = Actor(cfg.architecture, cfg.hidden, cfg.lstm_units)
        actor.load_state_dict(learner_ckpt["actor"])
        ok, t = meets_target(LoadedPolicy(actor, {"window": cfg.window, "weights_sha256": "in-training"}),
                             eval_episodes)
        c = learner_ckpt["counters"]
        state.update(env_steps=c["env_steps"], updates=c["updates"], train_s=c["wall_s"])
        print(f"  ours: {done} episodes, {c['wall_s']:.0f} s training, mean TH {t['mean_th_s']:.3f} s, "
              f"collisions {t['collisions']}", flush=True)
        if ok:
            state["target_s"] = c["wall_s"]
            raise Stop
        if time.perf_counter() - t0 > budget_s:
            raise Stop

    with contextlib.suppress(Stop):
        main(cfg, out, progress=progress)
    return state


def run_sb3(budget_s: float, eval_episodes: int, eval_every: int) -> dict[str, float | None]:
    from stable_baselines3 import DDPG
    from stable_baselines3.common.noise import OrnsteinUhlenbeckActionNoise

    torch.set_num_threads(1)
    env = make()  # FollowingEnv in the paper's cage, r_sc included
    noise = OrnsteinUhlenbeckActionNoise(mean=np.zeros(1), sigma=0.2 * np.ones(1), theta=0.15)
    model = DDPG("MlpPolicy", env, learning_rate=1e-4, buffer_size=1_000_000, learning_starts=20_000,
                 batch_size=64, tau=1e-3, gamma=0.99, train_freq=1, gradient_steps=1, action_noise=noise,
                 policy_kwargs={"net_arch": {"pi": [50, 50, 50], "qf": [50]}}, seed=0, verbose=0)
    state: dict[str, float | None] = {"target_s": None}
    train_s, steps = 0.0, 0
    while train_s < budget_s:
        t = time.perf_counter()
        model.learn(total_timesteps=eval_every, reset_num_timesteps=False)
        train_s += time.perf_counter() - t
        steps += eval_every
        ok, tab = meets_target(SB3Policy(model), eval_episodes)
        updates = max(0, steps - 20_000)
        state.update(env_steps=steps, updates=updates, train_s=train_s)
        print(f"  SB3: {steps:,} steps, {train_s:.0f} s training, mean TH {tab['mean_th_s']:.3f} s, "
              f"collisions {tab['collisions']}", flush=True)
        if ok:
            state["target_s"] = train_s
            break
    return state


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--budget-s", type=float, default=600.0, help="training wall time allowed to each [s]")
    ap.add_argument("--eval-episodes", type=int, default=16)
    ap.add_argument("--eval-every", type=int, default=25_000, help="SB3 steps between target checks")
    args = ap.parse_args()
    torch.set_num_threads(1)
    print(f"budget {args.budget_s:.0f} s of training each; target: no collision, mean TH 2.0 +/- 0.05 s "
          f"on {args.eval_episodes} naturalistic episodes (cages off)")
    ours = run_ours(args.budget_s, args.eval_episodes)
    sb3 = run_sb3(args.budget_s, args.eval_episodes, args.eval_every)

    def rate(d: dict[str, float | None], key: str, per: float = 1.0) -> float:
        return float(d[key] or 0) * per / float(d["train_s"] or 1)

    seq = cfgmod.TrainConfig().window
    rows = [("env-steps/s", rate(ours, "env_steps"), rate(sb3, "env_steps")),
            ("samples learnt/s", rate(ours, "updates", 64 * seq), rate(sb3, "updates", 64))]
    print(f"{'':22s} {'ours':>12s} {'SB3':>12s} {'ours/SB3':>9s}")
    for name, a, b in rows:
        print(f"{name:22s} {a:12,.0f} {b:12,.0f} {a / max(b, 1e-9):8.1f}x")
    ta, tb = ours["target_s"], sb3["target_s"]
    if ta is not None and tb is not None:
        print(f"wall time to the target: ours {ta:.0f} s, SB3 {tb:.0f} s: {tb / ta:.1f}x faster")
    elif ta is not None:
        print(f"wall time to the target: ours {ta:.0f} s; SB3 did not reach it in {sb3['train_s']:.0f} s: "
              f"at least {float(sb3['train_s'] or 0) / ta:.1f}x faster")
    else:
        print("wall time to the target: ours did not reach it within the budget")


if __name__ == "__main__":
    main()
