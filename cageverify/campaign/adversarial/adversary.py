"""The adversary of the adversarial campaign: its configuration and its MDP (observation,
action, reward) over the batched simulator (docs/adversarial.md)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np

from cageverify import rules
from cageverify.errors import InputError
from cageverify.ops import NumpyOps
from cageverify.sim.lead import LeadParams, governor
from cageverify.sim.vector import SimConfig, VectorFollowing
from cageverify.spec import Metric
from cageverify.train.a2c import MLP, A2CConfig

#: lead speed ranges of the paper's adversarial tests [m/s]
SPEED_RANGES: dict[str, tuple[float, float]] = {"training": (17.0, 40.0), "low": (12.0, 30.0)}
#: divides [v_lead, v_host, v_rel, TH, a_lead] before the adversary's first layer: m/s, m/s, m/s, s, m/s^2
OBS_SCALE = (40.0, 40.0, 10.0, 5.0, 5.0)
TH_OBS_CAP_S = 10.0  # [s] TH cap in the observation


class AdversaryConfigError(InputError):
    """An adversary configuration or speed range that is malformed."""


def _default_a2c() -> A2CConfig:
    # rewards reach 100 per step near contact: scaled by 0.1 for learning so values stay O(10-100)
    return A2CConfig(n_steps=16, lr=7e-4, ent_coef=0.0, init_log_std=-0.5, reward_scale=0.1)


@dataclass(frozen=True)
class AdversaryConfig:
    """Everything an adversary run depends on besides the follower, speed range, seed and episodes."""

    a2c: A2CConfig = field(default_factory=_default_a2c)
    hidden: int = 64  # units in each of the 2 tanh layers of the policy and of the value net
    num_envs: int = 16  # episodes run in parallel (one round)
    episode_steps: int = 1500  # [steps] 60 s at 25 Hz (the paper gives no length)
    a_min_mps2: float = -6.0  # [m/s^2] desired lead acceleration at u = -1 (emergency braking, PAPER.md)
    a_max_mps2: float = 2.0  # [m/s^2] at u = +1 (the naturalistic maximum)
    reward_cap: float = 100.0  # r_A = min(1 / TH, reward_cap) (the paper's 100)
    near_miss_th_s: float = 0.5  # [s] min TH below this without a collision is a near miss
    max_saved_per_kind: int = 5  # collision and near-miss cases saved per run (each)
    cage_enabled: bool = False  # the paper tests with the cages disabled
    spec: str = "kuutti2021"  # the cage spec (used when cage_enabled, and recorded in traces)
    init_headway_s: tuple[float, float] = (1.5, 3.0)  # [s] initial TH drawn per episode (the simulator's default)

    def __post_init__(self) -> None:
        for f in ("hidden", "num_envs", "episode_steps"):
            if getattr(self, f) < 1:
                raise AdversaryConfigError(None, f, "must be at least 1")
        if self.max_saved_per_kind < 0:
            raise AdversaryConfigError(None, "max_saved_per_kind", "must be >= 0")
        for f in ("a_min_mps2", "a_max_mps2", "reward_cap", "near_miss_th_s"):
            if not math.isfinite(getattr(self, f)):
                raise AdversaryConfigError(None, f, "must be a finite number")
        if not -12.0 <= self.a_min_mps2 < self.a_max_mps2 <= 12.0:
            raise AdversaryConfigError(None, "a_min_mps2", "need -12 <= a_min < a_max <= 12 m/s^2 "
                                       "(the range a scenario file may hold)")
        lo, hi = self.init_headway_s
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
            raise AdversaryConfigError(None, "init_headway_s", "need 0 < low <= high")
        if self.reward_cap <= 0 or self.near_miss_th_s < 0:
            raise AdversaryConfigError(None, "reward_cap", "reward_cap must be > 0 and near_miss_th_s >= 0")

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, doc: Mapping[str, Any]) -> AdversaryConfig:
        """From a JSON-able mapping of (some of) the fields; ``a2c`` may be a mapping too."""
        known = {f.name for f in fields(cls)}
        vals: dict[str, Any] = {}
        for k, v in doc.items():
            if k not in known:
                raise AdversaryConfigError(None, k, "unknown adversary config field")
            vals[k] = v
        a2c = vals.get("a2c")
        if isinstance(a2c, Mapping):
            a_known = {f.name for f in fields(A2CConfig)}
            for k in a2c:
                if k not in a_known:
                    raise AdversaryConfigError(None, f"a2c.{k}", "unknown A2C field")
            try:
                vals["a2c"] = A2CConfig(**{**asdict(_default_a2c()), **a2c})
            except (TypeError, ValueError) as err:
                raise AdversaryConfigError(None, "a2c", str(err)) from None
        if "init_headway_s" in vals:
            try:
                lo, hi = (float(x) for x in vals["init_headway_s"])
            except (TypeError, ValueError):
                raise AdversaryConfigError(None, "init_headway_s", "expected [low, high]") from None
            vals["init_headway_s"] = (lo, hi)
        try:
            return cls(**vals)
        except TypeError as err:
            raise AdversaryConfigError(None, None, str(err)) from None


def lead_speed_range(name: str) -> tuple[float, float]:
    try:
        return SPEED_RANGES[name]
    except KeyError:
        raise AdversaryConfigError(None, "speed_range",
                                   f"unknown speed range {name!r} (allowed: {', '.join(SPEED_RANGES)})") from None


def sim_config(cfg: AdversaryConfig, speed: str) -> SimConfig:
    """The simulator of an adversary run: the lead's speed range set, so initial states are drawn in it."""
    v_min, v_max = lead_speed_range(speed)
    return SimConfig(lead=LeadParams(v_min_mps=v_min, v_max_mps=v_max), episode_steps=cfg.episode_steps,
                     init_headway_s=cfg.init_headway_s)


# ---------------------------------------------------------------- the adversary's MDP


def time_headway(gap_m: np.ndarray, v_host_mps: np.ndarray, v_lead_mps: np.ndarray) -> np.ndarray:
    """TH with the cage rules' corners: 0 at contact, +inf for a host at rest."""
    ops = NumpyOps()
    th = rules.metrics(ops, np.asarray(gap_m, dtype=np.float64), np.asarray(v_host_mps, dtype=np.float64),
                       np.asarray(v_lead_mps, dtype=np.float64))[Metric.TIME_HEADWAY]
    return np.where(th.infinite, np.inf, th.value)


def adversary_reward(th_s: np.ndarray, cap: float = 100.0) -> np.ndarray:
    """r_A = min(1 / TH, cap): TH = 0 gives cap, TH = +inf gives 0."""
    th = np.asarray(th_s, dtype=np.float64)
    inv = np.divide(1.0, th, out=np.full(th.shape, np.inf), where=th > 0)
    return np.minimum(inv, cap)


def action_to_accel(u: np.ndarray, a_min_mps2: float, a_max_mps2: float) -> np.ndarray:
    """Desired lead acceleration [m/s^2] of an action: u in [-1, 1] (clipped) onto [a_min, a_max]."""
    u = np.clip(np.asarray(u, dtype=np.float64), -1.0, 1.0)
    return a_min_mps2 + (u + 1.0) * 0.5 * (a_max_mps2 - a_min_mps2)


def lead_command(u: np.ndarray, v_lead_mps: np.ndarray, cfg: AdversaryConfig, sim: SimConfig) -> np.ndarray:
    """The lead acceleration fed to the simulator: the action's desired value through the speed governor."""
    desired = action_to_accel(u, cfg.a_min_mps2, cfg.a_max_mps2)
    v = np.asarray(v_lead_mps, dtype=np.float64)
    out: np.ndarray = governor(NumpyOps(), desired, np.zeros_like(v), v, sim.vehicle.dt_s, sim.lead)
    return out


def observation(env: VectorFollowing, a_lead_mps2: np.ndarray) -> np.ndarray:
    """[v_lead, v_host, v_rel, TH (capped), a_lead] of the current state, float32 (N, 5)."""
    th = np.minimum(time_headway(env.gap, env.v, env.v_lead), TH_OBS_CAP_S)
    return np.stack([env.v_lead, env.v, env.v - env.v_lead, th, a_lead_mps2], axis=1).astype(np.float32)


def adversary_nets(cfg: AdversaryConfig) -> tuple[MLP, MLP]:
    # small final layer for the policy (Andrychowicz et al. 2021): the first actions are near u = 0
    return (MLP(OBS_SCALE, cfg.hidden, 2, squash=True, out_gain=0.01), MLP(OBS_SCALE, cfg.hidden, 2))


# ---------------------------------------------------------------- recording episodes


__all__ = ["OBS_SCALE", "SPEED_RANGES", "TH_OBS_CAP_S", "AdversaryConfig", "AdversaryConfigError", "action_to_accel",
           "adversary_nets", "adversary_reward", "lead_command", "lead_speed_range", "observation", "sim_config",
           "time_headway"]
