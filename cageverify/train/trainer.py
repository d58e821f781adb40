"""DDPG with safety cages as weak supervision (the paper's method), readable top to bottom.

``main(cfg, out_dir)`` trains one model. Episodes are collected in *rounds* of
``num_envs`` parallel episodes through the batched simulator; within a round,
one gradient update follows every ``env_steps_per_update`` environment steps
once ``warmup_steps`` have been collected. The safety cage, when enabled,
arbitrates every action (the environment applies the cage's command) and the
penalty r_sc = -0.1 is added on steps where it intervened.

Checkpoints are written atomically at the end of every round; ``resume=True``
restarts from the last one, and because every random stream (episode seeds,
exploration noise, replay sampling, torch) is saved with it, a resumed run
gives exactly the result of an uninterrupted one with the same seed.

Metrics (one JSON line per episode, CleanRL-style namespaces):
``charts/episode_return``, ``charts/episode_length``, ``charts/collision``,
``cage/interventions``, ``cage/breaches``, ``charts/noise_scale``,
``losses/critic``, ``losses/actor``, ``charts/env_steps``, ``charts/wall_s``.
"""

from __future__ import annotations

import io
import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from cageverify.io import atomic_write_bytes, atomic_write_text
from cageverify.sim.loop import RewardParams
from cageverify.sim.vector import SimConfig, VectorFollowing
from cageverify.spec import resolve as resolve_spec
from cageverify.train.config import TrainConfig
from cageverify.train.export import export_policy
from cageverify.train.nets import Actor, Critic
from cageverify.train.replay import SequenceReplay

log = logging.getLogger(__name__)

CHECKPOINT = "checkpoint.pt"
METRICS = "metrics.jsonl"


@dataclass(frozen=True)
class TrainResult:
    out_dir: Path
    episodes: int
    env_steps: int
    updates: int
    collisions: int
    wall_s: float


def episode_seed(cfg: TrainConfig, episode: int) -> int:
    """The seed of training episode ``episode``: a function of the run seed only."""
    return int(np.random.SeedSequence([cfg.seed, episode]).generate_state(1)[0])


class Learner:
    """Networks, optimisers, replay and random streams: everything a checkpoint holds."""

    def __init__(self, cfg: TrainConfig) -> None:
        self.cfg = cfg
        torch.manual_seed(cfg.seed)
        self.actor = Actor(cfg.architecture, cfg.hidden, cfg.lstm_units)
        self.critic = Critic(cfg.hidden)
        self.actor_t = Actor(cfg.architecture, cfg.hidden, cfg.lstm_units)
        self.critic_t = Critic(cfg.hidden)
        self.actor_t.load_state_dict(self.actor.state_dict())
        self.critic_t.load_state_dict(self.critic.state_dict())
        self.opt_a = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_lr)
        self.opt_c = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr)
        noise_seq, sample_seq = np.random.SeedSequence(cfg.seed).spawn(2)
        self.noise_rng = np.random.default_rng(noise_seq)
        self.sample_rng = np.random.default_rng(sample_seq)
        self.replay = SequenceReplay(cfg.num_envs, cfg.replay_size, cfg.window)
        self.round = 0
        self.env_steps = 0
        self.updates = 0
        self.episodes_logged = 0
        self.collisions = 0
        self.wall_s = 0.0

    # ------------------------------------------------------------ acting

    @torch.no_grad()
    def act(self, window: np.ndarray) -> np.ndarray:
        """Deterministic actions for (N, W, 4) observation windows."""
        return self.actor(torch.from_numpy(window)).numpy()[:, -1].astype(np.float64)

    # ------------------------------------------------------------ learning

    def update(self) -> tuple[float, float]:
        cfg = self.cfg
        b = self.replay.sample(self.sample_rng, cfg.batch_size)
        obs, act, rew = torch.from_numpy(b.obs), torch.from_numpy(b.action), torch.from_numpy(b.reward)
        nobs, term = torch.from_numpy(b.next_obs), torch.from_numpy(b.terminal)
        with torch.no_grad():
            y = rew + cfg.gamma * (1.0 - term) * self.critic_t(nobs, self.actor_t(nobs))
        q = self.critic(obs, act)
        loss_c = nn.functional.mse_loss(q, y)
        self.opt_c.zero_grad()
        loss_c.backward()
        nn.utils.clip_grad_norm_(self.critic.parameters(), cfg.max_grad_norm)
        self.opt_c.step()
        loss_a = -self.critic(obs, self.actor(obs)).mean()
        self.opt_a.zero_grad()
        loss_a.backward()
        nn.utils.clip_grad_norm_(self.actor.parameters(), cfg.max_grad_norm)
        self.opt_a.step()
        with torch.no_grad():
            for net, tgt in ((self.actor, self.actor_t), (self.critic, self.critic_t)):
                for p, pt in zip(net.parameters(), tgt.parameters(), strict=True):
                    pt.mul_(1.0 - cfg.tau).add_(p, alpha=cfg.tau)
        self.updates += 1
        return float(loss_c.detach()), float(loss_a.detach())

    # ------------------------------------------------------------ checkpoints

    def state(self) -> dict[str, Any]:
        return {
            "config": self.cfg.to_json(),
            "actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
            "actor_t": self.actor_t.state_dict(), "critic_t": self.critic_t.state_dict(),
            "opt_a": self.opt_a.state_dict(), "opt_c": self.opt_c.state_dict(),
            "replay": {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in self.replay.state().items()},
            "noise_rng": self.noise_rng.bit_generator.state, "sample_rng": self.sample_rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
            "counters": {"round": self.round, "env_steps": self.env_steps, "updates": self.updates,
                         "episodes_logged": self.episodes_logged, "collisions": self.collisions,
                         "wall_s": self.wall_s},
        }

    def load_state(self, st: dict[str, Any]) -> None:
        for name in ("actor", "critic", "actor_t", "critic_t", "opt_a", "opt_c"):
            getattr(self, name).load_state_dict(st[name])
        self.replay.load_state({k: v.numpy() for k, v in st["replay"].items()})
        self.noise_rng.bit_generator.state = st["noise_rng"]
        self.sample_rng.bit_generator.state = st["sample_rng"]
        torch.set_rng_state(st["torch_rng"])
        for k, v in st["counters"].items():
            setattr(self, k, v)

    def save(self, out_dir: Path) -> None:
        buf = io.BytesIO()
        torch.save(self.state(), buf)
        atomic_write_bytes(out_dir / CHECKPOINT, buf.getvalue())


def _env(cfg: TrainConfig) -> VectorFollowing:
    spec = resolve_spec(cfg.spec)
    sim = SimConfig(reward=RewardParams(penalty_on=cfg.cage and cfg.cage_penalty), episode_steps=cfg.episode_steps)
    return VectorFollowing(cfg.num_envs, spec, cage_enabled=cfg.cage, config=sim)


def main(cfg: TrainConfig, out_dir: str | Path, *, resume: bool = False,
         progress: Callable[[int, int], None] | None = None) -> TrainResult:
    """Train one model into ``out_dir`` (metrics, checkpoint, final policy)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1)  # small networks: threads cost more than they give, and results stay exact
    learner = Learner(cfg)
    if resume and (out / CHECKPOINT).is_file():
        learner.load_state(torch.load(out / CHECKPOINT, weights_only=False))
        _truncate_metrics(out / METRICS, learner.episodes_logged)
        log.info("resumed %s at round %d", out, learner.round)
    elif (out / METRICS).exists():
        (out / METRICS).unlink()
    atomic_write_text(out / "config.json", json.dumps(cfg.to_json(), indent=2) + "\n")
    env = _env(cfg)
    n = cfg.num_envs
    rounds = -(-cfg.episodes // n)
    W = cfg.window
    streams = np.arange(n)
    while learner.round < rounds:
        t0 = time.perf_counter()
        first = learner.round * n
        obs = env.reset([episode_seed(cfg, first + i) for i in range(n)])
        window = np.repeat(obs[:, None, :], W, axis=1)
        ou = np.zeros(n)
        scale = cfg.noise_scale * cfg.noise_decay ** (first + np.arange(n))
        ret, inter, breach = np.zeros(n), np.zeros(n, np.int64), np.zeros(n, np.int64)
        losses: list[tuple[float, float]] = []
        since = 0
        while not env.done.all():
            running = ~env.done
            ou += cfg.ou_theta * (cfg.ou_mu - ou) + cfg.ou_sigma * learner.noise_rng.standard_normal(n)
            action = np.clip(learner.act(window) + scale * ou, -1.0, 1.0)
            nobs, reward, term, _trunc, info = env.step(action)
            stored = action if cfg.stored_action == "policy" else info["throttle"] - info["brake"]
            live = streams[running]
            learner.replay.add(live, obs[live], stored[live], reward[live], nobs[live],
                               term[live].astype(np.float32), np.full(live.size, first) + live)
            ret += reward
            inter += info["intervened"] & running
            breach += info["breach"] & running
            window[:, :-1] = window[:, 1:]
            window[:, -1] = nobs
            obs = nobs
            k = int(running.sum())
            learner.env_steps += k
            since += k
            if learner.env_steps >= cfg.warmup_steps:
                while since >= cfg.env_steps_per_update:
                    losses.append(learner.update())
                    since -= cfg.env_steps_per_update
            else:
                since = 0
        learner.wall_s += time.perf_counter() - t0
        lc, la = (float(np.mean([x[0] for x in losses])), float(np.mean([x[1] for x in losses]))) if losses else (None, None)
        lines = []
        for i in range(n):
            ep = first + i
            if ep >= cfg.episodes:
                continue
            learner.collisions += int(env.collided[i])
            lines.append(json.dumps({
                "episode": ep, "seed": episode_seed(cfg, ep),
                "charts/episode_return": float(ret[i]), "charts/episode_length": int(env.t[i]),
                "charts/collision": bool(env.collided[i]), "cage/interventions": int(inter[i]),
                "cage/breaches": int(breach[i]), "charts/noise_scale": float(scale[i]),
                "losses/critic": lc, "losses/actor": la, "charts/env_steps": learner.env_steps,
                "charts/updates": learner.updates, "charts/wall_s": round(learner.wall_s, 3),
            }))
        with open(out / METRICS, "a", encoding="utf-8") as f:
            f.write("".join(line + "\n" for line in lines))
        learner.episodes_logged += len(lines)
        learner.round += 1
        learner.save(out)
        if progress is not None:
            progress(min(learner.round * n, cfg.episodes), cfg.episodes)
    export_policy(learner.actor, cfg, env.spec.sha256, out / "policy")
    return TrainResult(out, learner.episodes_logged, learner.env_steps, learner.updates, learner.collisions,
                       learner.wall_s)


def _truncate_metrics(path: Path, lines: int) -> None:
    """Drop metric lines written after the checkpoint a resume starts from."""
    if not path.is_file():
        return
    kept = path.read_text(encoding="utf-8").splitlines(keepends=True)[:lines]
    atomic_write_text(path, "".join(kept))
