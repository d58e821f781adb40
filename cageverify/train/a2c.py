"""Synchronous advantage actor-critic (A2C, Mnih et al. 2016), readable top to bottom.

One implementation serves two agents:

* the **A2C follower** (the paper's earlier baseline, Kuutti et al. 2019): it
  drives the host on the ordinary naturalistic task, with the DDPG models'
  observation [v, v_dot, v_rel, TH] and the environment's reward
  (:func:`train_follower`, config ``training/a2c.toml``);
* the **adversary** of :mod:`cageverify.campaign.adversarial`, driving the
  lead vehicle's acceleration against a fixed follower.

Algorithm (every hyperparameter is a field of :class:`A2CConfig`):

    rollout   N parallel episodes, ``n_steps`` steps each, actions sampled from
              pi(a | s) = Normal(mu(s), sigma), mu(s) = tanh(...) in [-1, 1],
              log sigma one learned scalar (state-independent); the
              environment receives clip(a, -1, 1) (the log-probability is
              that of the unclipped sample a);
    advantage delta_t = r_t + gamma V(s_{t+1}) [not terminal] - V(s_t)
              A_t     = delta_t + gamma lambda A_{t+1} [episode not over at t]
              with ``gae_lambda`` = 1 (the default) this is exactly the
              n-step return with bootstrapping, R_t = A_t + V(s_t):
              R_t = r_t + gamma r_{t+1} + ... + gamma^(n-t) V(s_n), bootstrapped
              from V(s_{t+1}) where an episode is cut by its time limit and
              from 0 where it ended in a terminal state (a collision);
    loss      L = -mean(log pi(a_t|s_t) A_t) + c_v mean((R_t - V(s_t))^2)
                  - c_e H(pi)
              one optimiser step per rollout, gradients clipped to a global
              norm of ``max_grad_norm``.

The exported follower is the deterministic policy a = mu(s) (the Gaussian's
mean), in the exact format of :func:`cageverify.train.export.load_policy`.

Determinism: the networks are initialised from ``torch.manual_seed(seed)``
inside :func:`torch.random.fork_rng` (the caller's torch stream is untouched);
the exploration noise comes from a numpy generator seeded from the run seed;
episode seeds are a function of the run seed and the episode index; torch runs
single-threaded inside the loops (restored afterwards). The same seed gives
the same metrics and weights bit for bit; wall time (``charts/wall_s``) is the
only field that differs.

Metrics of the follower (one JSON line per finished episode, CleanRL-style):
``charts/episode_return``, ``charts/episode_length``, ``charts/collision``,
``cage/interventions``, ``cage/breaches``, ``charts/action_std``,
``losses/policy``, ``losses/value``, ``losses/entropy``, ``losses/grad_norm``,
``losses/explained_variance``, ``charts/env_steps``, ``charts/updates``,
``charts/wall_s``.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import nn

from cageverify.errors import InputError
from cageverify.io import atomic_write_text, load_json, safe_component
from cageverify.sim.loop import RewardParams
from cageverify.sim.vector import SimConfig, VectorFollowing
from cageverify.spec import resolve as resolve_spec
from cageverify.train.config import ConfigError, ConfigValueError, TrainConfig, read_toml
from cageverify.train.export import export_policy, sha256_bytes
from cageverify.train.nets import OBS_SCALE, Actor

log = logging.getLogger(__name__)

METRICS = "metrics.jsonl"
ALGORITHM = "a2c"


# ---------------------------------------------------------------- hyperparameters


@dataclass(frozen=True)
class A2CConfig:
    """A2C hyperparameters (Mnih et al. 2016; defaults after Stable-Baselines3's A2C
    where the paper leaves a value open)."""

    n_steps: int = 16  # [steps] rollout length per update (Mnih et al.: t_max = 5)
    gamma: float = 0.99  # [-] discount
    gae_lambda: float = 1.0  # [-] 1.0: plain n-step returns with bootstrapping (A2C); < 1: GAE
    lr: float = 7e-4  # learning rate
    optimizer: str = "rmsprop"  # "rmsprop" (Mnih et al.) or "adam"
    rmsprop_alpha: float = 0.99  # RMSProp decay
    optimizer_eps: float = 1e-5  # RMSProp / Adam epsilon
    ent_coef: float = 0.0  # c_e, weight of the entropy bonus
    vf_coef: float = 0.5  # c_v, weight of the value loss
    max_grad_norm: float = 0.5  # global gradient-norm clip
    init_log_std: float = -0.5  # log sigma at the start (sigma = 0.61)
    min_log_std: float = -5.0  # log sigma is clamped from below in the loss (sigma >= 0.0067)
    reward_scale: float = 1.0  # rewards are multiplied by this for learning only (logged returns are raw)
    normalize_advantage: bool = False  # standardise advantages per rollout

    def __post_init__(self) -> None:
        if self.n_steps < 1:
            raise ValueError("n_steps must be at least 1")
        if not 0 < self.gamma <= 1 or not 0 <= self.gae_lambda <= 1:
            raise ValueError("gamma must be in (0, 1] and gae_lambda in [0, 1]")
        if self.optimizer not in ("rmsprop", "adam"):
            raise ValueError(f"optimizer must be 'rmsprop' or 'adam', not {self.optimizer!r}")
        for f in ("lr", "max_grad_norm", "reward_scale", "optimizer_eps"):
            v = getattr(self, f)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{f} must be a positive number")
        for f in ("ent_coef", "vf_coef"):
            v = getattr(self, f)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{f} must be a non-negative number")
        if not (math.isfinite(self.init_log_std) and math.isfinite(self.min_log_std)
                and self.min_log_std <= self.init_log_std):
            raise ValueError("init_log_std and min_log_std must be finite, min_log_std <= init_log_std")


# ---------------------------------------------------------------- networks


class MLP(nn.Module):
    """Observation (..., obs_dim) scaled by ``obs_scale`` -> (...,): tanh layers, linear or tanh output."""

    obs_scale: torch.Tensor

    def __init__(self, obs_scale: tuple[float, ...], hidden: int, layers: int = 2, *, squash: bool = False,
                 out_gain: float = 1.0) -> None:
        super().__init__()
        self.register_buffer("obs_scale", torch.tensor(obs_scale, dtype=torch.float32))
        mods: list[nn.Module] = []
        width = len(obs_scale)
        for _ in range(layers):
            mods += [nn.Linear(width, hidden), nn.Tanh()]
            width = hidden
        self.body = nn.Sequential(*mods)
        self.head = nn.Linear(width, 1)
        nn.init.orthogonal_(self.head.weight, gain=out_gain)
        nn.init.zeros_(self.head.bias)
        self.squash = squash

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        y = self.head(self.body(obs / self.obs_scale)).squeeze(-1)
        return torch.tanh(y) if self.squash else y


class WindowActor(nn.Module):
    """:class:`cageverify.train.nets.Actor` (the exportable follower) over windows:
    (B, W, 4) -> the action of the window's last step (B,)."""

    def __init__(self, actor: Actor) -> None:
        super().__init__()
        self.actor = actor

    def forward(self, window: torch.Tensor) -> torch.Tensor:
        return self.actor(window)[:, -1]


class LastObs(nn.Module):
    """A value network on the last observation of a window: (B, W, D) -> (B,)."""

    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, window: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = self.net(window[:, -1])
        return out


# ---------------------------------------------------------------- the learner


class Rollout(NamedTuple):
    """``n_steps`` x N transitions, time-major. ``valid`` marks envs that were running."""

    obs: np.ndarray  # (T, N, *obs_shape) float32
    action: np.ndarray  # (T, N) the *unclipped* Gaussian sample
    reward: np.ndarray  # (T, N) scaled reward
    next_obs: np.ndarray  # (T, N, *obs_shape) the observation after the step (the final one at an episode end)
    terminal: np.ndarray  # (T, N) bool: the episode ended in a terminal state (no bootstrap)
    done: np.ndarray  # (T, N) bool: the episode ended (terminal or time limit)
    valid: np.ndarray  # (T, N) bool: the env was running at this step


class RolloutBuffer:
    """Collects one rollout step by step."""

    def __init__(self) -> None:
        self.rows: list[tuple[np.ndarray, ...]] = []

    def add(self, obs: np.ndarray, action: np.ndarray, reward: np.ndarray, next_obs: np.ndarray,
            terminal: np.ndarray, done: np.ndarray, valid: np.ndarray) -> None:
        self.rows.append((np.array(obs, dtype=np.float32), np.array(action, dtype=np.float64),
                          np.array(reward, dtype=np.float64), np.array(next_obs, dtype=np.float32),
                          np.array(terminal, dtype=bool), np.array(done, dtype=bool), np.array(valid, dtype=bool)))

    def __len__(self) -> int:
        return len(self.rows)

    def take(self) -> Rollout:
        cols = [np.stack(c) for c in zip(*self.rows, strict=True)]
        self.rows = []
        return Rollout(*cols)


def advantages(reward: np.ndarray, value: np.ndarray, next_value: np.ndarray, terminal: np.ndarray,
               done: np.ndarray, gamma: float, lam: float) -> np.ndarray:
    """A_t of the module docstring over a (T, N) rollout (float64)."""
    T = reward.shape[0]
    adv = np.zeros_like(reward, dtype=np.float64)
    nxt = np.zeros(reward.shape[1:], dtype=np.float64)
    for t in range(T - 1, -1, -1):
        delta = reward[t] + gamma * next_value[t] * (~terminal[t]) - value[t]
        nxt = delta + gamma * lam * (~done[t]) * nxt
        adv[t] = nxt
    return adv


class A2C:
    """Policy mean network, value network, state-independent log-std, optimiser, noise stream."""

    def __init__(self, cfg: A2CConfig, policy: nn.Module, value: nn.Module, noise_seed: int | Any) -> None:
        self.cfg = cfg
        self.policy = policy
        self.value = value
        self.log_std = nn.Parameter(torch.tensor(float(cfg.init_log_std), dtype=torch.float32))
        params = [*policy.parameters(), *value.parameters(), self.log_std]
        self.params = params
        if cfg.optimizer == "rmsprop":
            self.opt: torch.optim.Optimizer = torch.optim.RMSprop(params, lr=cfg.lr, alpha=cfg.rmsprop_alpha,
                                                                  eps=cfg.optimizer_eps)
        else:
            self.opt = torch.optim.Adam(params, lr=cfg.lr, eps=cfg.optimizer_eps)
        self.rng = np.random.default_rng(noise_seed)
        self.updates = 0

    @property
    def std(self) -> float:
        return float(torch.exp(self.log_std.detach().clamp(min=self.cfg.min_log_std)))

    @torch.no_grad()
    def mean(self, obs: np.ndarray) -> np.ndarray:
        """The deterministic action mu(s) for a batch of observations (float64)."""
        return self.policy(torch.from_numpy(np.asarray(obs, dtype=np.float32))).numpy().astype(np.float64)

    def sample(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(unclipped Gaussian sample, clipped action for the environment)."""
        mu = self.mean(obs)
        raw = mu + self.std * self.rng.standard_normal(mu.shape)
        return raw, np.clip(raw, -1.0, 1.0)

    def update(self, ro: Rollout) -> dict[str, float]:
        """One A2C step on a rollout; returns the loss terms (namespaced ``losses/``)."""
        cfg = self.cfg
        T, N = ro.reward.shape
        obs = torch.from_numpy(ro.obs.reshape(T * N, *ro.obs.shape[2:]))
        with torch.no_grad():
            v_next = self.value(torch.from_numpy(ro.next_obs.reshape(T * N, *ro.next_obs.shape[2:])))
            v_next = v_next.numpy().astype(np.float64).reshape(T, N)
        v = self.value(obs)
        v_old = v.detach().numpy().astype(np.float64).reshape(T, N)
        adv = advantages(ro.reward, v_old, v_next, ro.terminal, ro.done, cfg.gamma, cfg.gae_lambda)
        ret = adv + v_old
        mask = ro.valid.reshape(-1)
        n_valid = int(mask.sum())
        if n_valid == 0:
            return {}
        m = torch.from_numpy(mask)
        adv_t = torch.from_numpy(adv.reshape(-1)[mask])
        if cfg.normalize_advantage and n_valid > 1:
            adv_t = (adv_t - adv_t.mean()) / (adv_t.std() + 1e-8)
        ret_t = torch.from_numpy(ret.reshape(-1)[mask]).float()
        mu = self.policy(obs)[m]
        log_std = self.log_std.clamp(min=cfg.min_log_std)
        a = torch.from_numpy(ro.action.reshape(-1)[mask]).float()
        # log N(a; mu, sigma) and the entropy of a Gaussian, written out (no sampling involved)
        logp = -0.5 * ((a - mu) / torch.exp(log_std)) ** 2 - log_std - 0.5 * math.log(2 * math.pi)
        entropy = 0.5 + 0.5 * math.log(2 * math.pi) + log_std
        loss_pi = -(logp * adv_t.float()).mean()
        loss_v = ((ret_t - v[m]) ** 2).mean()
        loss = loss_pi + cfg.vf_coef * loss_v - cfg.ent_coef * entropy
        self.opt.zero_grad()
        loss.backward()
        grad_norm = nn.utils.clip_grad_norm_(self.params, cfg.max_grad_norm)
        self.opt.step()
        self.updates += 1
        var = float(np.var(ret.reshape(-1)[mask]))
        ev = float(1.0 - np.var((ret - v_old).reshape(-1)[mask]) / var) if var > 0 else float("nan")
        return {"losses/policy": float(loss_pi.detach()), "losses/value": float(loss_v.detach()),
                "losses/entropy": float(entropy.detach()), "losses/grad_norm": float(grad_norm),
                "losses/explained_variance": ev}

    def state_sha256(self) -> str:
        """SHA-256 of every learned parameter (for provenance and determinism checks)."""
        h = []
        for p in self.params:
            h.append(p.detach().numpy().astype(np.float32).tobytes())
        return sha256_bytes(b"".join(h))


@contextmanager
def single_thread() -> Iterator[None]:
    """torch on one thread inside the block (exact, and faster for nets this small)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def seeded_init(seed: int, build: Callable[[], Any]) -> Any:
    """``build()`` under ``torch.manual_seed(seed)``, leaving the caller's torch stream untouched."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return build()


def episode_seed(run_seed: int, episode: int) -> int:
    """The seed of episode ``episode`` of a run: a function of the run seed and the index only."""
    return int(np.random.SeedSequence([run_seed, episode]).generate_state(1)[0])


# ---------------------------------------------------------------- the follower


@dataclass(frozen=True)
class FollowerConfig:
    """The A2C vehicle follower: model, task and budget; ``a2c`` holds the algorithm's hyperparameters."""

    name: str = "a2c"
    architecture: str = "shallow"  # nets.Actor: "shallow" (1 x hidden) or "deep" (3 x hidden, LSTM)
    hidden: int = 50  # hidden units of the actor (Table 1's 50) and of each of the value net's 2 layers
    lstm_units: int = 16  # deep actor only
    seq_len: int = 8  # deep actor only: observation window
    cage: bool = False  # the cage arbitrates the applied action in training
    cage_penalty: bool = False  # r_sc = -0.1 where it intervenes (only with cage = true)
    spec: str = "kuutti2021"
    num_envs: int = 16  # parallel episodes
    episode_steps: int = 7500  # 5 min at 25 Hz, as in the paper
    total_env_steps: int = 2_000_000  # budget: env steps over all episodes (partial episodes are not logged)
    a2c: A2CConfig = field(default_factory=A2CConfig)

    def __post_init__(self) -> None:
        if self.architecture not in ("deep", "shallow"):
            raise ValueError(f"architecture must be 'deep' or 'shallow', not {self.architecture!r}")
        for f in ("hidden", "lstm_units", "seq_len", "num_envs", "episode_steps", "total_env_steps"):
            if getattr(self, f) < 1:
                raise ValueError(f"{f} must be at least 1")

    @property
    def window(self) -> int:
        return self.seq_len if self.architecture == "deep" else 1

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def _typed(p: Path, where: str, cls: type, doc: dict[str, Any]) -> dict[str, Any]:
    known = {f.name for f in fields(cls)}
    defaults = cls()
    out: dict[str, Any] = {}
    for key, val in doc.items():
        name = f"{where}{key}"
        if key not in known:
            raise ConfigError(p, name, "unknown field")
        want = type(getattr(defaults, key))
        if want is A2CConfig:
            if not isinstance(val, dict):
                raise ConfigError(p, name, "expected a table")
            out[key] = A2CConfig(**_typed(p, f"{name}.", A2CConfig, val))
            continue
        ok = isinstance(val, want) and not (want is int and isinstance(val, bool))
        if want is float and isinstance(val, int) and not isinstance(val, bool):
            val, ok = float(val), True
        if not ok:
            raise ConfigError(p, name, f"expected {want.__name__}, got {type(val).__name__}")
        out[key] = val
    return out


#: the most a follower config file may ask for (Table 1 and the paper's budget beside each):
#: far above any run here, low enough that no file asks for many GB or years of compute
FOLLOWER_LIMITS: dict[str, tuple[int, str]] = {
    "hidden": (256, "Table 1: 50"), "lstm_units": (256, "Table 1: 16"), "seq_len": (64, "ours: 8"),
    "num_envs": (256, "ours: 16"), "episode_steps": (90_000, "the paper: 7,500"),
    "total_env_steps": (10**9, "ours: 2e6"), "a2c.n_steps": (100_000, "ours: 16"),
}


def _check_follower(cfg: FollowerConfig) -> None:
    safe_component(cfg.name, None, "name")  # it may name the run's folder
    for f, (hi, ours) in FOLLOWER_LIMITS.items():
        value = getattr(cfg.a2c, f[4:]) if f.startswith("a2c.") else getattr(cfg, f)
        if value > hi:
            raise ConfigValueError(f, f"must be at most {hi:,} ({ours}), got {value:.3g}")


def load_config(path: str | Path, **overrides: Any) -> FollowerConfig:
    """A follower config from TOML (fields of :class:`FollowerConfig`, ``[a2c]`` of :class:`A2CConfig`),
    every field range-checked, sizes within :data:`FOLLOWER_LIMITS`."""
    p = Path(path)
    doc = read_toml(p)
    try:
        values = _typed(p, "", FollowerConfig, doc)
        cfg = replace(FollowerConfig(**values), **{k: v for k, v in overrides.items() if v is not None})
        _check_follower(cfg)
        if "name" not in values:  # an empty or cut-off file is not the default model by accident
            raise ConfigValueError("name", "missing required key (a config names its model)")
        return cfg
    except ConfigValueError as err:
        raise ConfigError(p, err.field, err.problem) from None
    except InputError as err:
        raise ConfigError(p, err.field, err.problem) from None
    except ValueError as err:
        raise ConfigError(p, None, str(err)) from None


def follower_nets(cfg: FollowerConfig) -> tuple[Actor, nn.Module]:
    """The exportable actor (its tanh output is the Gaussian mean) and a value network."""
    actor = Actor(cfg.architecture, cfg.hidden, cfg.lstm_units)
    value = LastObs(MLP(OBS_SCALE, cfg.hidden, 2))
    return actor, value


def _follower_env(cfg: FollowerConfig) -> VectorFollowing:
    sim = SimConfig(reward=RewardParams(penalty_on=cfg.cage and cfg.cage_penalty), episode_steps=cfg.episode_steps)
    return VectorFollowing(cfg.num_envs, resolve_spec(cfg.spec), cage_enabled=cfg.cage, config=sim)


def run_config(cfg: FollowerConfig, seed: int) -> dict[str, Any]:
    """What ``config.json`` and the policy card record: algorithm, seed and every field."""
    return {"algorithm": ALGORITHM, "seed": seed, **cfg.to_json()}


def train_follower(cfg: FollowerConfig, out_dir: str | Path, *, seed: int,
                   progress: Callable[[int, int], None] | None = None) -> Path:
    """Train the A2C follower into ``out_dir``; returns the exported policy folder ``out_dir/policy``.

    ``out_dir`` receives ``config.json``, ``metrics.jsonl`` and ``policy/``
    (loadable by :func:`cageverify.train.export.load_policy`; the exported
    action is the Gaussian mean). ``progress(env_steps, total_env_steps)``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / METRICS).unlink(missing_ok=True)
    meta = run_config(cfg, seed)
    atomic_write_text(out / "config.json", json.dumps(meta, indent=2) + "\n")
    # ---- seeding: networks from torch's seed, noise from its own numpy stream, episodes from (seed, index)
    actor, value = seeded_init(seed, lambda: follower_nets(cfg))
    agent = A2C(cfg.a2c, WindowActor(actor), value, np.random.SeedSequence([seed, 0x5EED]))
    env = _follower_env(cfg)
    n, W = cfg.num_envs, cfg.window
    with single_thread():
        obs = env.reset([episode_seed(seed, i) for i in range(n)])
        episode = np.arange(n)  # the episode index each env is running
        next_episode = n
        window = np.repeat(obs[:, None, :], W, axis=1)
        ret, inter, breach = np.zeros(n), np.zeros(n, np.int64), np.zeros(n, np.int64)
        buf = RolloutBuffer()
        losses: dict[str, float] = {}
        env_steps, wall, t0 = 0, 0.0, time.perf_counter()
        logged: list[tuple[int, str]] = []
        all_valid = np.ones(n, dtype=bool)
        while env_steps < cfg.total_env_steps:
            for _ in range(cfg.a2c.n_steps):
                raw, act = agent.sample(window)
                nobs, reward, term, trunc, info = env.step(act)
                done = term | trunc
                nwin = np.concatenate([window[:, 1:], nobs[:, None, :]], axis=1)
                buf.add(window, raw, reward * cfg.a2c.reward_scale, nwin, term, done, all_valid)
                ret += reward
                inter += info["intervened"]
                breach += info["breach"]
                env_steps += n
                window = nwin
                for i in np.flatnonzero(done).tolist():
                    ep = int(episode[i])
                    logged.append((ep, json.dumps({
                        "episode": ep, "seed": episode_seed(seed, ep),
                        "charts/episode_return": float(ret[i]), "charts/episode_length": int(env.t[i]),
                        "charts/collision": bool(env.collided[i]), "cage/interventions": int(inter[i]),
                        "cage/breaches": int(breach[i]), "charts/action_std": agent.std, **losses,
                        "charts/env_steps": env_steps, "charts/updates": agent.updates,
                        "charts/wall_s": round(wall + time.perf_counter() - t0, 3)})))
                    o = env.reset([episode_seed(seed, next_episode)], indices=[i])
                    episode[i] = next_episode
                    next_episode += 1
                    window[i] = o[i]
                    ret[i], inter[i], breach[i] = 0.0, 0, 0
            losses = agent.update(buf.take())
            if logged:
                with open(out / METRICS, "a", encoding="utf-8") as f:
                    f.write("".join(line + "\n" for _, line in logged))
                logged = []
            if progress is not None:
                progress(min(env_steps, cfg.total_env_steps), cfg.total_env_steps)
        wall += time.perf_counter() - t0
    log.info("a2c follower: %d env steps, %d updates, %d episodes in %.1f s", env_steps, agent.updates,
             next_episode - n, wall)
    return export_follower(actor, cfg, seed, env.spec.sha256, out / "policy")


def export_follower(actor: Actor, cfg: FollowerConfig, seed: int, spec_sha256: str, out_dir: str | Path) -> Path:
    """Export through :func:`~cageverify.train.export.export_policy` (weights, ONNX, card with
    its hashes), then record the A2C config in the card instead of a DDPG one."""
    shape = TrainConfig(name=cfg.name, architecture=cfg.architecture, hidden=cfg.hidden,
                        lstm_units=cfg.lstm_units, seq_len=cfg.seq_len, cage=cfg.cage,
                        cage_penalty=cfg.cage_penalty, spec=cfg.spec)
    folder = export_policy(actor, shape, spec_sha256, out_dir)
    card_path = folder / "policy.json"
    card = load_json(card_path)
    meta = run_config(cfg, seed)
    card["algorithm"] = ALGORITHM
    card["action"] = ("one value in [-1, 1]: positive gas pedal, negative brake pedal "
                      "(the mean of the A2C Gaussian policy, tanh output)")
    card["config"] = meta
    card["config_sha256"] = sha256_bytes(json.dumps(meta, sort_keys=True).encode())
    atomic_write_text(card_path, json.dumps(card, indent=2) + "\n")
    return folder
