"""The gymnasium env of the paper's task, and the cage as an ``ActionWrapper``.

``FollowingEnv`` — longitudinal vehicle following on a straight single-lane road.

=================  ===========================================================
observation        ``[v, v_dot, v_rel, TH]`` float32:

                   ====  ============  =========  ==========================
                   idx   name          unit       range
                   ====  ============  =========  ==========================
                   0     v             m/s        [0, 80] host speed
                   1     v_dot         m/s^2      [-15, 15] host acceleration
                   2     v_rel         m/s        [-80, 80] v_host - v_lead (closing speed)
                   3     TH            s          [0, 10] gap / v, capped at 10 s
                   ====  ============  =========  ==========================
action             ``[a]`` float32 in [-1, 1]: positive gas pedal, negative brake pedal
reward             :mod:`cageverify.sim.loop` (about 1 per step at a 2 s headway)
termination        collision (gap <= 0)
truncation         5 min (7500 steps at 25 Hz), or a scenario's duration
reset options      ``{"scenario": Scenario}`` drives a scripted scenario instead
=================  ===========================================================

The env itself applies the action as given (no cage). Wrap it in
:class:`CageWrapper` to supervise any policy with a spec: the wrapper
arbitrates each action from the true state and reports per-cage brakes,
intervention and fault flags in ``info``.
"""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

from cageverify import runtime
from cageverify.sim import ENV_ID
from cageverify.sim.scenario import Scenario
from cageverify.sim.vector import OBS_HIGH, OBS_LOW, SimConfig, VectorFollowing
from cageverify.spec import CageSpec
from cageverify.spec import resolve as resolve_spec


class FollowingEnv(gym.Env[np.ndarray, np.ndarray]):
    metadata = {"render_modes": [], "render_fps": 25}  # noqa: RUF012  (gymnasium declares it so)

    def __init__(self, config: SimConfig | None = None, spec: CageSpec | None = None) -> None:
        # the spec here is only what the info reports as cage demands; no cage is applied
        self._vec = VectorFollowing(1, spec, cage_enabled=False, config=config)
        self.observation_space = gym.spaces.Box(OBS_LOW, OBS_HIGH, dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.episode_seed: int | None = None

    @property
    def vector(self) -> VectorFollowing:
        return self._vec

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        scenario = (options or {}).get("scenario")
        if scenario is not None and not isinstance(scenario, Scenario):
            raise TypeError("options['scenario'] must be a cageverify.sim.scenario.Scenario")
        # the episode's own seed: the one given, else one drawn from the env's generator
        self.episode_seed = int(seed) if seed is not None else int(self.np_random.integers(2**31 - 1))
        obs = self._vec.reset([self.episode_seed], scenarios=[scenario])
        return obs[0], self._info_reset()

    def _info_reset(self) -> dict[str, Any]:
        v = self._vec
        return {"gap_m": float(v.gap[0]), "v_host_mps": float(v.v[0]), "v_lead_mps": float(v.v_lead[0]),
                "mu": float(v.mu[0]), "episode_seed": self.episode_seed}

    def step(self, action: Any) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        if self._vec.done[0]:
            raise RuntimeError("step() called on a finished episode: call reset() first")
        a = np.asarray(action, dtype=np.float64).reshape(1)
        obs, reward, term, trunc, info = self._vec.step(a)
        scalar = {k: (bool(x[0]) if x.dtype == bool else float(x[0])) for k, x in info.items()
                  if isinstance(x, np.ndarray) and x.shape == (1,)}
        return obs[0], float(reward[0]), bool(term[0]), bool(trunc[0]), scalar


class CageWrapper(gym.ActionWrapper[np.ndarray, np.ndarray, np.ndarray]):
    """Supervise any following env with a cage spec (eq. (13) arbitration).

    ``info["cage"]`` holds each cage's demand, the applied throttle and brake,
    ``intervened`` and ``fault``; ``info["policy_action"]`` the action asked for.
    """

    def __init__(self, env: gym.Env[np.ndarray, np.ndarray], spec: CageSpec | None = None) -> None:
        super().__init__(env)
        self.cage_spec = spec if spec is not None else resolve_spec(None)
        self._last: runtime.CageResult | None = None

    def _state(self) -> VectorFollowing:
        base = self.env.unwrapped
        if not isinstance(base, FollowingEnv):
            raise TypeError("CageWrapper needs a FollowingEnv underneath")
        return base.vector

    def action(self, action: np.ndarray) -> np.ndarray:
        v = self._state()
        a = np.asarray(action, dtype=np.float64).reshape(1)
        res = runtime.evaluate(self.cage_spec, v.gap[:1], v.v[:1], v.v_lead[:1], a, backend="numpy")
        self._last = res
        return np.asarray(res.action, dtype=np.float64)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, term, trunc, info = self.env.step(self.action(action))
        res = self._last
        assert res is not None
        rp = self._state().cfg.reward
        if rp.penalty_on and bool(res.intervened[0]):
            reward = float(reward) + float(rp.cage_penalty)  # r_sc, as in the batched env
        info = dict(info)
        info["policy_action"] = float(np.asarray(action, dtype=np.float64).reshape(-1)[0])
        info["cage"] = {
            "brakes": {k: float(b[0]) for k, b in res.cage_brake.items()},
            "throttle": float(res.throttle[0]), "brake": float(res.brake[0]),
            "intervened": bool(res.intervened[0]), "fault": bool(res.fault[0]),
        }
        return obs, reward, term, trunc, info


def make(spec: CageSpec | None = None, *, caged: bool = True, config: SimConfig | None = None) -> gym.Env[Any, Any]:
    """The env, wrapped in the cage of ``spec`` (default: the paper's) unless ``caged=False``."""
    env: gym.Env[Any, Any] = FollowingEnv(config=config, spec=spec)
    return CageWrapper(env, spec) if caged else env


if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="cageverify.sim.env:FollowingEnv")
