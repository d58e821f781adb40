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

A checkpoint is someone else's file as much as a config is: it holds only tensors,
dicts, lists, strings and numbers, and is loaded with ``torch.load(weights_only=True)``,
so a pickle that would run code is refused, never run. Its size is bounded by what the
config's replay memory can hold (:func:`checkpoint_max_bytes`), and every part of it is
checked against the config (keys, shapes, element types, counters) before it is used:
anything else is an :class:`~cageverify.errors.InputError` naming the checkpoint and
the field.

Metrics (one JSON line per episode, CleanRL-style namespaces):
``charts/episode_return``, ``charts/episode_length``, ``charts/collision``,
``cage/interventions``, ``cage/breaches``, ``charts/noise_scale``,
``losses/critic``, ``losses/actor``, ``charts/env_steps``, ``charts/wall_s``.
"""

from __future__ import annotations

import io
import json
import logging
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from cageverify.errors import InputError
from cageverify.io import atomic_write_bytes, atomic_write_text, read_bytes, read_text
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
#: the most a metrics file read on resume may hold (one line of about 400 bytes per episode)
METRICS_MAX_BYTES = 256 * 2**20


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

    def max_checkpoint_bytes(self) -> int:
        """The most bytes a checkpoint of this config may take: twice what its replay memory,
        networks, target networks and Adam moments hold, plus 16 MiB of framing (the default
        config's checkpoint is about 50 MiB; the bound is then about 120 MiB)."""
        replay = sum(int(a.nbytes) for a in self.replay.state().values())
        params = sum(p.numel() * p.element_size() for net in (self.actor, self.critic) for p in net.parameters())
        return 2 * (replay + 4 * params) + 16 * 2**20

    def load_state(self, st: object, source: str | Path = CHECKPOINT) -> None:
        """Restore a checkpoint's state, every part checked against this config first: a
        problem is an InputError naming ``source`` and the field."""
        st = _fields(st, source, "", _STATE_KEYS)
        config = st["config"]
        if not isinstance(config, dict):
            raise InputError(source, "config", f"must be a table of the run's config, not {type(config).__name__}")
        mine = self.cfg.to_json()
        for key in _SHAPING:
            if config.get(key) != mine[key]:
                raise InputError(source, f"config.{key}", f"the checkpoint was written with {key} = "
                                 f"{config.get(key)!r}, the config has {mine[key]!r}: not a checkpoint of this run")
        for name in ("actor", "critic", "actor_t", "critic_t"):
            sd = st[name]
            if not isinstance(sd, dict) or not all(isinstance(k, str) and isinstance(v, torch.Tensor)
                                                   for k, v in sd.items()):
                raise InputError(source, name, "must be a state dict of named tensors")
            try:
                getattr(self, name).load_state_dict(sd)
            except (RuntimeError, ValueError, TypeError, KeyError) as e:
                raise InputError(source, name, f"does not fit the config's network ({_first_line(e)})") from None
        for name, net in (("opt_a", self.actor), ("opt_c", self.critic)):
            self._load_optimiser(name, net, st[name], source)
        self._load_replay(st["replay"], source)
        for name in ("noise_rng", "sample_rng"):
            rng: np.random.Generator = getattr(self, name)
            v = st[name]
            if not isinstance(v, dict) or v.get("bit_generator") != type(rng.bit_generator).__name__:
                raise InputError(source, name, f"must be the state of a {type(rng.bit_generator).__name__} "
                                 "bit generator")
            try:
                rng.bit_generator.state = v
            except (TypeError, ValueError, KeyError, OverflowError) as e:
                raise InputError(source, name, f"not a bit generator state ({_first_line(e)})") from None
        t = st["torch_rng"]
        now = torch.get_rng_state()
        if not isinstance(t, torch.Tensor) or t.dtype != now.dtype or t.shape != now.shape:
            raise InputError(source, "torch_rng", f"must be a {now.dtype} tensor of shape {list(now.shape)}")
        try:
            torch.set_rng_state(t)
        except RuntimeError as e:
            raise InputError(source, "torch_rng", f"not a torch generator state ({_first_line(e)})") from None
        counters = _fields(st["counters"], source, "counters", {*_COUNTERS, "wall_s"})
        for key in _COUNTERS:
            v = counters[key]
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise InputError(source, f"counters.{key}", f"must be a non-negative integer, not {v!r}")
        wall = counters["wall_s"]
        if isinstance(wall, bool) or not isinstance(wall, int | float) or not math.isfinite(wall) or wall < 0:
            raise InputError(source, "counters.wall_s", f"must be a non-negative number of seconds, not {wall!r}")
        for key in _COUNTERS:
            setattr(self, key, counters[key])
        self.wall_s = float(wall)

    def _load_optimiser(self, name: str, net: nn.Module, sd: object, source: str | Path) -> None:
        opt: torch.optim.Optimizer = getattr(self, name)
        if not isinstance(sd, dict):
            raise InputError(source, name, "must be an optimiser state dict")
        try:
            opt.load_state_dict(sd)
        except (RuntimeError, ValueError, TypeError, KeyError, IndexError) as e:
            raise InputError(source, name, f"does not fit the config's optimiser ({_first_line(e)})") from None
        # load_state_dict casts the moments but never checks their shapes: a wrong one would
        # fail only at the first update, as a traceback
        for i, p in enumerate(net.parameters()):
            for key, v in opt.state.get(p, {}).items():
                if key == "step":
                    ok = (isinstance(v, torch.Tensor) and v.numel() == 1) or isinstance(v, int | float)
                else:
                    ok = isinstance(v, torch.Tensor) and v.shape == p.shape
                if not ok:
                    raise InputError(source, f"{name}.state[{i}].{key}", "does not fit the parameter "
                                     f"of shape {list(p.shape)}")

    def _load_replay(self, replay: object, source: str | Path) -> None:
        mine = self.replay.state()
        got = _fields(replay, source, "replay", set(mine))
        arrays: dict[str, np.ndarray] = {}
        for key, want in mine.items():
            v = got[key]
            if not isinstance(v, torch.Tensor):
                raise InputError(source, f"replay.{key}", f"must be a tensor, not {type(v).__name__}")
            a = v.detach().cpu().numpy()
            if a.shape != want.shape or a.dtype != want.dtype:
                raise InputError(source, f"replay.{key}", f"is {a.dtype} of shape {list(a.shape)}, the config's "
                                 f"replay memory is {want.dtype} of shape {list(want.shape)}")
            arrays[key] = a
        cap = self.replay.cap
        for key, top in (("head", cap - 1), ("count", cap)):
            if arrays[key].size and (arrays[key].min() < 0 or arrays[key].max() > top):
                raise InputError(source, f"replay.{key}", f"must lie in [0, {top}]")
        self.replay.load_state(arrays)

    def save(self, out_dir: Path) -> None:
        buf = io.BytesIO()
        torch.save(self.state(), buf)
        atomic_write_bytes(out_dir / CHECKPOINT, buf.getvalue())

    def resume(self, path: Path) -> None:
        """Restore the checkpoint at ``path`` (see :func:`load_checkpoint`)."""
        self.load_state(load_checkpoint(path, max_bytes=self.max_checkpoint_bytes()), path)


#: what a checkpoint holds (Learner.state)
_STATE_KEYS = {"config", "actor", "critic", "actor_t", "critic_t", "opt_a", "opt_c", "replay", "noise_rng",
               "sample_rng", "torch_rng", "counters"}
_COUNTERS = ("round", "env_steps", "updates", "episodes_logged", "collisions")
#: the config fields that shape a checkpoint's tensors
_SHAPING = ("architecture", "hidden", "lstm_units", "num_envs", "replay_size", "seq_len")


def _first_line(e: BaseException) -> str:
    lines = [line.strip() for line in str(e).splitlines() if line.strip()]
    text = lines[0] if lines else type(e).__name__
    return text if len(text) <= 200 else f"{text[:200]}..."


def _fields(value: object, source: str | Path, name: str, keys: set[str]) -> dict[str, Any]:
    """``value`` as a dict holding exactly ``keys``; else an InputError naming the first problem."""
    where = f"{name}." if name else ""
    if not isinstance(value, dict):
        raise InputError(source, name or None, f"must be a dict, not {type(value).__name__}")
    missing = sorted(keys - value.keys(), key=str)
    if missing:
        raise InputError(source, f"{where}{missing[0]}", "missing")
    unknown = sorted(str(k) for k in value.keys() - keys)
    if unknown:
        raise InputError(source, f"{where}{unknown[0][:80]}", f"unknown key (expected: {', '.join(sorted(keys))})")
    return value


def load_checkpoint(path: str | Path, *, max_bytes: int) -> object:
    """A checkpoint's contents, read without running any code it might carry: at most
    ``max_bytes`` of a regular file, unpickled by ``torch.load(weights_only=True)``, which
    rebuilds only tensors, containers, strings and numbers. A pickle that names anything
    else (a ``__reduce__`` calling ``os.system``, say) is refused, unrun."""
    import pickle
    import warnings

    p = Path(path)
    data = read_bytes(p, None, max_bytes=max_bytes)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # torch warns about pickle protocols on the way to refusing
            return torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        named = next((line.split("GLOBAL", 1)[1].split()[0] for line in str(e).splitlines() if "GLOBAL " in line),
                     None)
        why = f"its pickle names {named}, which could run code" if named else \
            "its pickle holds more than tensors, containers, strings and numbers"
        raise InputError(p, None, f"not a weights-only checkpoint ({why}): refused, nothing in it was run") from None
    except Exception as e:  # torch's zip reader: RuntimeError; a truncated pickle: EOFError, ValueError ...
        raise InputError(p, None, f"not a PyTorch checkpoint ({_first_line(e)})") from None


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
    if resume and os.path.lexists(out / CHECKPOINT):  # a FIFO or a dangling link there is refused, not skipped
        learner.resume(out / CHECKPOINT)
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
    if not os.path.lexists(path):
        return
    kept = read_text(path, None, max_bytes=METRICS_MAX_BYTES).splitlines(keepends=True)[:lines]
    atomic_write_text(path, "".join(kept))
