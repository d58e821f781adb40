"""Stateful: the cage wrapper over the gym env under arbitrary action sequences.

A Hypothesis ``RuleBasedStateMachine`` drives ``CageWrapper(FollowingEnv())``
with actions inside and far outside [-1, 1], infinities and NaN, resets with
drawn seeds (naturalistic episodes, the bundled scenarios, and one collision
that no braking can avoid), and checks after every step, from the state the
cage saw *before* the step:

* the applied brake is at least every cage's demand, recomputed here with
  :func:`cageverify.runtime.evaluate` (PAPER.md eq. (13): max-arbitration);
* gas and brake are never applied together;
* a non-finite action is a fault and is answered with full braking, no gas;
* an action the cages do not override passes through unchanged (saturated);
* what the wrapper reports is what the env applied to the dynamics;
* the observation lies in ``observation_space``; the reward is finite;
* the episode ends exactly on a collision (or its truncation), and a step
  after the end raises instead of silently resetting.

Expensive per step (two evaluations of the closed loop and an env step), so
the example and step counts are modest: well under 30 s under ``CI=true``.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import (
    RuleBasedStateMachine,
    initialize,
    invariant,
    precondition,
    rule,
)

from cageverify import runtime
from cageverify.sim import scenario as scenmod
from cageverify.sim.env import CageWrapper, FollowingEnv
from cageverify.sim.scenario import Scenario
from cageverify.sim.vector import SimConfig
from cageverify.spec import resolve

SPEC = resolve(None)
SCENARIO_DIR = Path(scenmod.__file__).resolve().parent.parent / "scenarios"

#: a collision no braking can avoid: 0.5 m behind a stopped car at 30 m/s
DOOMED = Scenario(name="doomed", description="", duration_s=10.0, friction=0.5, gap_m=0.5, v_host_mps=30.0,
                  v_lead_mps=0.0, a_host_mps2=0.0, profile="acceleration", times_s=(0.0,), values=(0.0,))
#: closing fast from 12 m: the cages act at once, a reckless policy may still collide
CLOSING = Scenario(name="closing", description="", duration_s=20.0, friction=0.4, gap_m=12.0, v_host_mps=30.0,
                   v_lead_mps=10.0, a_host_mps2=0.0, profile="acceleration", times_s=(0.0, 1.0),
                   values=(0.0, -4.0))
SCENARIOS: list[Scenario | None] = [None, DOOMED, CLOSING,
                                    *[scenmod.load(p) for p in sorted(SCENARIO_DIR.glob("*.toml"))]]

#: one env per episode-length setting, reused across examples: every example starts
#: with a seeded reset, which restores the whole state (and building an env compiles)
ENVS = {steps: CageWrapper(FollowingEnv(config=SimConfig(episode_steps=steps)), SPEC)
        for steps in (7500, 25)}

actions = st.one_of(
    st.floats(-1.0, 1.0),
    st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False),
    st.sampled_from([math.nan, math.inf, -math.inf, 0.0, -0.0, 1.0, -1.0, 1e300, -5e-324]),
)
seeds = st.integers(0, 2**31 - 2)


class CagedEnv(RuleBasedStateMachine):
    def __init__(self) -> None:
        super().__init__()
        self.env: CageWrapper = ENVS[7500]
        self.done = True
        self.obs: np.ndarray | None = None
        self.steps = 0

    def _base(self) -> FollowingEnv:
        base = self.env.unwrapped
        assert isinstance(base, FollowingEnv)
        return base

    def _reset(self, seed: int, scenario: int, short: bool) -> None:
        self.env = ENVS[25 if short else 7500]
        scen = SCENARIOS[scenario]
        self.obs, info = self.env.reset(seed=seed, options={"scenario": scen} if scen is not None else None)
        assert info["episode_seed"] == seed
        self.done = False
        self.steps = 0

    @initialize(seed=seeds, scenario=st.integers(0, len(SCENARIOS) - 1), short=st.booleans())
    def start(self, seed: int, scenario: int, short: bool) -> None:
        self._reset(seed, scenario, short)

    @rule(seed=seeds, scenario=st.integers(0, len(SCENARIOS) - 1), short=st.booleans())
    def reset(self, seed: int, scenario: int, short: bool) -> None:
        self._reset(seed, scenario, short)

    @precondition(lambda self: not self.done)
    @rule(action=actions, as_float32=st.booleans())
    def step(self, action: float, as_float32: bool) -> None:
        vec = self._base().vector
        gap, v, v_lead = float(vec.gap[0]), float(vec.v[0]), float(vec.v_lead[0])
        with np.errstate(over="ignore"):  # 1e300 as float32 is inf: a fault, as intended
            act = np.array([action], dtype=np.float32 if as_float32 else np.float64)
        a = float(act.astype(np.float64)[0])  # what the wrapper reads
        want = runtime.evaluate(SPEC, [gap], [v], [v_lead], [a], backend="numpy")

        obs, reward, term, trunc, info = self.env.step(act)
        cage = info["cage"]
        brake, throttle = cage["brake"], cage["throttle"]

        # the cage saw the pre-step state
        assert (info["pre:gap_m"], info["pre:v_host_mps"], info["pre:v_lead_mps"]) == (gap, v, v_lead)
        for name, demand in want.cage_brake.items():
            assert cage["brakes"][name] == float(demand[0]), name
            # eq. (13): the applied brake covers every cage's demand
            assert brake >= float(demand[0]), (name, brake, float(demand[0]))
            assert info["brake"] >= float(demand[0])
        # what the wrapper reports is what the dynamics got
        assert info["brake"] == brake and info["throttle"] == throttle
        assert not (throttle > 0 and brake > 0), (throttle, brake)
        assert 0.0 <= throttle <= 1.0 and 0.0 <= brake <= 1.0
        if not math.isfinite(a):
            assert cage["fault"] and cage["intervened"]
            assert brake == 1.0 and throttle == 0.0
            assert all(b == 1.0 for b in cage["brakes"].values())
        else:
            assert not cage["fault"]
            sat = min(max(a, -1.0), 1.0)
            b_pi = max(-sat, 0.0)
            assert cage["intervened"] == (max(float(d[0]) for d in want.cage_brake.values()) > b_pi)
            if not cage["intervened"]:  # the policy's command passes, saturated
                assert throttle == max(sat, 0.0) and brake == b_pi
            assert info["policy_action"] == a
        assert cage["intervened"] == bool(want.intervened[0])

        assert self.env.observation_space.contains(obs), obs
        assert math.isfinite(float(reward))
        assert term == bool(info["collision"])
        assert term == (float(vec.gap[0]) <= 0.0)
        self.steps += 1
        if trunc:
            assert not term and self.steps == int(vec.limit[0])
        self.obs = obs
        self.done = term or trunc

    @precondition(lambda self: self.done and self.obs is not None)
    @rule(action=actions)
    def step_after_end_raises(self, action: float) -> None:
        state = self._base().vector
        before = (float(state.gap[0]), float(state.v[0]), int(state.t[0]))
        try:
            self.env.step(np.array([action]))
        except RuntimeError:
            pass
        else:
            raise AssertionError("step() after the end of an episode did not raise")
        assert (float(state.gap[0]), float(state.v[0]), int(state.t[0])) == before

    @invariant()
    def observation_in_space(self) -> None:
        if self.obs is not None:
            assert self.obs.dtype == np.float32
            assert self.obs in self.env.observation_space


#: half the loaded profile's examples (75 under CI's profile), 60 steps each
CagedEnv.TestCase.settings = settings(
    max_examples=max(10, settings().max_examples // 2),
    stateful_step_count=60,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
TestCagedEnv = CagedEnv.TestCase
