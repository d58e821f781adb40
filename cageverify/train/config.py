"""Training configuration: every hyperparameter in one documented dataclass.

Table 1 of the paper (PAPER.md) gives the network hyperparameters; the rest
(schedule, budget, which action the replay buffer stores) are our documented
choices. A config is a TOML file of these field names; unknown, mistyped or
out-of-range fields are a one-line error naming the file and the field (exit
code 2), e.g. ``cfg.toml: actor_lr: must be a finite number in (0, 1], got nan``.

Two kinds of range: what a value must satisfy to mean anything (a finite,
positive learning rate; a warm-up of zero steps or more) holds for every
:class:`TrainConfig`, however it is made; how large a size a *file* may ask for
(:data:`SIZE_LIMITS`, so that a config from someone else cannot ask for many GB
or years of compute) is checked by :func:`load`.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

from cageverify.errors import InputError
from cageverify.io import load_toml, safe_component


class ConfigError(InputError):
    """A training config that cannot be read or is malformed."""


class ConfigValueError(ValueError):
    """A field of a :class:`TrainConfig` out of its range (``load`` names the file with it)."""

    def __init__(self, field: str, problem: str) -> None:
        self.field, self.problem = field, problem
        super().__init__(f"{field}: {problem}")


#: the largest size a config file may ask for, per field, with the paper's value (Table 1,
#: PAPER.md) or ours beside it. The memory an update and the replay need grow with these:
#:
#: * replay: 52 bytes per stored step (4 + 4 float32 observations, 3 float32, 1 int64),
#:   so Table 1's 1e6 steps are 52 MB and the bound of 1e7 is 520 MB;
#: * one update: activations of ``batch_size x seq_len x hidden`` float32 numbers per
#:   layer, about 30 such tensors (3 feed-forward layers and the LSTM's gates, forward and
#:   backward, actor, critic and their targets): Table 1's 64 x 8 x 50 is ~3 MB, the bounds'
#:   512 x 64 x 256 ~1 GB, the most any combination of in-range values asks for;
#: * weights: ``hidden^2`` per layer, tiny at 256.
#:
#: Together at most ~1.5 GB, on a problem with 4 inputs the paper solves with 50 units. The
#: schedule bounds cap compute, not memory: 20 x the paper's 5000 episodes, episodes of an
#: hour at 25 Hz (ours: 5 min), 256 parallel episodes (ours: 16).
SIZE_LIMITS: dict[str, tuple[int, str]] = {
    "hidden": (256, "Table 1: 50"),
    "lstm_units": (256, "Table 1: 16"),
    "batch_size": (512, "Table 1: 64"),
    "replay_size": (10_000_000, "Table 1: 1e6"),
    "seq_len": (64, "ours: 8"),
    "episodes": (100_000, "the paper: 5000"),
    "num_envs": (256, "ours: 16"),
    "episode_steps": (90_000, "ours: 7500, 5 min at 25 Hz"),
    "env_steps_per_update": (1_000_000, "ours: 16"),
    "warmup_steps": (10_000_000_000, "ours: 20000"),
}

#: the seeds numpy's SeedSequence and torch.manual_seed both take
_SEED_MAX = 2**32 - 1


@dataclass(frozen=True)
class TrainConfig:
    name: str = "ddpg_sc"
    # --- model (PAPER.md): "deep" = 3 feed-forward layers of 50, LSTM of 16, tanh;
    #     "shallow" = 1 hidden layer of 50, no LSTM
    architecture: str = "deep"
    hidden: int = 50  # Table 1: hidden neurons in feedforward layers
    lstm_units: int = 16  # Table 1: LSTM units
    # --- safety cage in training
    cage: bool = True  # the applied action is the arbitrated one
    cage_penalty: bool = True  # r_sc = -0.1 on a step where a cage intervenes
    spec: str = "kuutti2021"  # bundled name or path of the cage spec
    # which action the replay buffer stores: "policy" (what the actor asked for) or
    # "applied" (what the cage let through). Shipped models use "policy": the cage is
    # then part of the environment the critic learns, so the penalty r_sc is charged
    # to the action that provoked it; with "applied" it would be charged to the
    # cage's own braking, teaching the critic that braking is penalised.
    stored_action: str = "policy"
    # --- Table 1
    batch_size: int = 64  # mini-batch size (sequences for the LSTM actor)
    gamma: float = 0.99  # discount
    actor_lr: float = 1e-4
    critic_lr: float = 1e-2
    replay_size: int = 1_000_000
    tau: float = 1e-3  # target mixing factor
    noise_scale: float = 1.0  # initial exploration noise scale
    noise_decay: float = 0.997  # per episode
    max_grad_norm: float = 0.5
    ou_mu: float = 0.0
    ou_theta: float = 0.15
    ou_sigma: float = 0.2
    # --- schedule (ours)
    episodes: int = 96  # training budget: 96 five-minute episodes (8 h of driving), see training/README.md
    num_envs: int = 16  # episodes collected in parallel (one round = num_envs episodes)
    episode_steps: int = 7500  # 5 min at 25 Hz, as in the paper
    seq_len: int = 8  # LSTM mini-batches: consecutive steps, state reset per sequence
    env_steps_per_update: int = 16  # one gradient update per vector step of 16 envs
    warmup_steps: int = 20_000  # env steps before the first update
    seed: int = 0

    def __post_init__(self) -> None:
        """What every field must satisfy to mean anything; a ConfigValueError names the field."""
        if self.architecture not in ("deep", "shallow"):
            raise ConfigValueError("architecture", f"must be 'deep' or 'shallow', not {self.architecture!r}")
        if self.stored_action not in ("policy", "applied"):
            raise ConfigValueError("stored_action", f"must be 'policy' or 'applied', not {self.stored_action!r}")
        for f in ("hidden", "lstm_units", "batch_size", "replay_size", "episodes", "num_envs",
                  "episode_steps", "seq_len", "env_steps_per_update"):
            _int_at_least(f, getattr(self, f), 1)
        _int_at_least("warmup_steps", self.warmup_steps, 0)
        _int_at_least("seed", self.seed, 0)
        if self.seed > _SEED_MAX:
            raise ConfigValueError("seed", f"must be at most 2**32 - 1, got {self.seed}")
        # rates: Adam's step and the target mixing are fractions of a parameter's scale; above 1
        # they only diverge. gamma = 1 and decay = 1 are allowed (no discount, constant noise).
        for f in ("actor_lr", "critic_lr", "gamma", "tau", "noise_decay"):
            _float_in(f, getattr(self, f), "in (0, 1]", lambda x: 0 < x <= 1)
        _float_in("max_grad_norm", self.max_grad_norm, "> 0", lambda x: x > 0)
        for f in ("noise_scale", "ou_sigma"):
            _float_in(f, getattr(self, f), ">= 0", lambda x: x >= 0)
        # the OU process x += theta (mu - x) + sigma N(0, 1), once per step: theta in [0, 1] keeps it
        # from oscillating (|1 - theta| > 1 diverges); mu is a pedal value in [-1, 1]
        _float_in("ou_theta", self.ou_theta, "in [0, 1]", lambda x: 0 <= x <= 1)
        _float_in("ou_mu", self.ou_mu, "in [-1, 1]", lambda x: -1 <= x <= 1)

    @property
    def window(self) -> int:
        """Observations the actor sees per decision: the LSTM's sequence, 1 when shallow."""
        return self.seq_len if self.architecture == "deep" else 1

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def _int_at_least(field: str, value: int, lo: int) -> None:
    if value < lo:
        raise ConfigValueError(field, f"must be at least {lo}, got {value}")


def _float_in(field: str, value: float, wanted: str, ok: Any) -> None:
    if not (math.isfinite(value) and ok(value)):
        raise ConfigValueError(field, f"must be a finite number {wanted}, got {value!r}")


def check_sizes(cfg: TrainConfig) -> None:
    """Every size within :data:`SIZE_LIMITS`, else a ConfigValueError naming the field."""
    for f, (hi, ours) in SIZE_LIMITS.items():
        value = getattr(cfg, f)
        if value > hi:
            shown = f"{value:.3g}" if value >= 10**12 else f"{value:,}"
            raise ConfigValueError(f, f"must be at most {hi:,} ({ours}), got {shown}")


def read_toml(p: Path) -> dict[str, Any]:
    """A config file's TOML document (a regular file of bounded size and nesting, see
    :func:`cageverify.io.load_toml`); an unreadable or malformed file is a ConfigError."""
    try:
        return load_toml(p)
    except InputError as err:
        raise ConfigError(err.source, err.field, err.problem) from None
    except ValueError as err:  # tomllib's int(): an integer of more than 4300 digits
        raise ConfigError(p, None, f"not valid TOML: {str(err).split(';')[0]}") from None


def load(path: str | Path, **overrides: Any) -> TrainConfig:
    """The config of a TOML file, with command-line ``overrides`` (None: not given).

    Every field is type- and range-checked (:meth:`TrainConfig.__post_init__`,
    :func:`check_sizes`); a problem of the file names the file and the field, a problem of
    an override names its option (``--episodes``)."""
    p = Path(path)
    doc = read_toml(p)
    known = {f.name: f for f in fields(TrainConfig)}
    defaults = TrainConfig()
    values: dict[str, Any] = {}
    for key, val in doc.items():
        if key not in known:
            raise ConfigError(p, key, "unknown field")
        want = type(getattr(defaults, key))
        ok = isinstance(val, want) and not (want is int and isinstance(val, bool))
        if want is float and isinstance(val, int) and not isinstance(val, bool):
            val, ok = float(val), True
        if not ok:
            raise ConfigError(p, key, f"expected {want.__name__}, got {type(val).__name__}")
        values[key] = val
    if "name" in values:  # it names the run folder and the exported policy
        try:
            safe_component(values["name"], p, "name")
        except InputError as err:
            raise ConfigError(p, "name", err.problem) from None
    try:
        cfg = TrainConfig(**values)
        check_sizes(cfg)
    except ConfigValueError as err:
        raise ConfigError(p, err.field, err.problem) from None
    if "name" not in values:  # an empty or cut-off file is not the default model by accident
        raise ConfigError(p, "name", "missing required key (a config names its model, e.g. name = \"ddpg\")")
    given = {k: v for k, v in overrides.items() if v is not None}
    for k in given:
        if k not in known:
            raise ConfigError(None, f"--{k.replace('_', '-')}", "not a training config field")
    try:
        cfg = replace(cfg, **given)
        check_sizes(cfg)
    except ConfigValueError as err:
        raise ConfigError(None, f"--{err.field.replace('_', '-')}", err.problem) from None
    return cfg
