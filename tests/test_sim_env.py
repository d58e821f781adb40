"""The gymnasium env, the cage wrapper and the batched simulator behind them.

* the gymnasium contract (``check_env``, the registered id, seeding, the error
  on a step after the episode ended);
* what :class:`~cageverify.sim.env.CageWrapper` reports and that it keeps a
  full-throttle driver out of collisions the raw env lets happen;
* that batching changes nothing: episode i of ``VectorFollowing(N)`` is the
  same episode, bit for bit, as that seed run alone, and the compiled step is
  bit-identical to its numpy evaluation;
* the reward's known answers at a held headway.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Callable
from fractions import Fraction
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from cageverify import runtime
from cageverify.sim import ENV_ID
from cageverify.sim.env import FollowingEnv, make
from cageverify.sim.policies import IDMPolicy
from cageverify.sim.scenario import Scenario
from cageverify.sim.vector import SimConfig, VectorFollowing
from cageverify.spec import resolve

SPEC = resolve(None)


def full_throttle(obs: np.ndarray) -> np.ndarray:
    """The most reckless driver: gas 1 whatever it sees."""
    return np.ones(np.asarray(obs).reshape(-1, 4).shape[0])


def steady_scenario(th_s: float, v_mps: float = 25.0, steps: int = 250) -> Scenario:
    """Both cars at v, the lead holding its speed, gap = th_s * v."""
    return Scenario(name=f"steady_{th_s}", description="", duration_s=steps * 0.04, friction=0.8,
                    gap_m=th_s * v_mps, v_host_mps=v_mps, v_lead_mps=v_mps, a_host_mps2=0.0,
                    profile="acceleration", times_s=(0.0,), values=(0.0,))


def run_env(env: gym.Env[Any, Any], seed: int, policy: Callable[[np.ndarray], np.ndarray], steps: int,
            options: dict[str, Any] | None = None) -> tuple[list[np.ndarray], list[float], list[bool]]:
    obs, _ = env.reset(seed=seed, options=options)
    observations, rewards, ends = [obs], [], []
    for _ in range(steps):
        obs, r, term, trunc, _info = env.step(policy(obs).astype(np.float32))
        observations.append(obs)
        rewards.append(float(r))
        ends.append(bool(term or trunc))
        if term or trunc:
            break
    return observations, rewards, ends


# ---------------------------------------------------------------- gymnasium contract


def test_check_env_following_env() -> None:
    """gymnasium's own checker passes on the raw env (spaces, reset/step contract,
    determinism of reset(seed))."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        # the only acceptable complaint: no render modes to test without gymnasium.make
        warnings.filterwarnings("ignore", message=".*render modes.*")
        check_env(FollowingEnv())


def test_check_env_registered_id() -> None:
    """The registered id makes the env; the checker passes without any warning."""
    env = gym.make(ENV_ID)
    assert isinstance(env.unwrapped, FollowingEnv)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped)
    env.close()


def test_registered_id_takes_config() -> None:
    """gym.make passes kwargs through: a 5-step episode truncates at step 5."""
    env = gym.make(ENV_ID, config=SimConfig(episode_steps=5))
    env.reset(seed=0)
    flags = [env.step(np.zeros(1, np.float32))[3] for _ in range(5)]
    assert flags == [False, False, False, False, True]


def test_spaces() -> None:
    """Observation [v, v_dot, v_rel, TH] float32 in the documented box; action [-1, 1]."""
    env = FollowingEnv()
    obs_space, act_space = env.observation_space, env.action_space
    assert isinstance(obs_space, gym.spaces.Box) and isinstance(act_space, gym.spaces.Box)
    assert obs_space.dtype == np.float32
    np.testing.assert_array_equal(obs_space.low, [0, -15, -80, 0])
    np.testing.assert_array_equal(obs_space.high, [80, 15, 80, 10])
    assert act_space.shape == (1,)
    np.testing.assert_array_equal(act_space.low, [-1])
    np.testing.assert_array_equal(act_space.high, [1])
    obs, info = env.reset(seed=3)
    assert obs.dtype == np.float32 and obs in env.observation_space
    assert info["episode_seed"] == 3
    # obs = [v, 0, v - v_lead, gap / v] of the reset state
    v, gap, vl = info["v_host_mps"], info["gap_m"], info["v_lead_mps"]
    np.testing.assert_allclose(obs, [v, 0.0, v - vl, gap / v], rtol=1e-6)


def test_reset_rejects_a_non_scenario() -> None:
    with pytest.raises(TypeError, match="scenario"):
        FollowingEnv().reset(seed=0, options={"scenario": "cut_in.toml"})


@pytest.mark.parametrize("caged", [False, True], ids=["raw", "caged"])
def test_same_seed_same_episode(caged: bool) -> None:
    """reset(seed=s) twice, on one env or on two, gives identical observations and
    rewards; another seed gives another episode."""
    idm = IDMPolicy()
    a, b = make(caged=caged), make(caged=caged)
    first = run_env(a, 42, idm, 400)
    again = run_env(a, 42, idm, 400)
    other_env = run_env(b, 42, idm, 400)
    for run in (again, other_env):
        assert len(run[0]) == len(first[0])
        for x, y in zip(first[0], run[0], strict=True):
            assert np.array_equal(x, y)
        assert run[1] == first[1]
    assert not np.array_equal(run_env(b, 43, idm, 1)[0][0], first[0][0])


def test_reset_without_seed_follows_the_first_seed() -> None:
    """After reset(seed=s), reset() draws its episode seed from the env's generator:
    two envs given the same first seed then play the same unseeded episodes."""
    a, b = FollowingEnv(), FollowingEnv()
    a.reset(seed=5)
    b.reset(seed=5)
    for _ in range(3):
        oa, ia = a.reset()
        ob, ib = b.reset()
        assert ia["episode_seed"] == ib["episode_seed"]
        assert ia["episode_seed"] != 5
        assert np.array_equal(oa, ob)


# ---------------------------------------------------------------- the cage wrapper


def test_cage_wrapper_info_reports_the_cage() -> None:
    """info["cage"]: each cage's demand (as the runtime computes it from the pre-step
    state), the applied pedals, intervened and fault; info["policy_action"]."""
    env = make()
    env.reset(seed=0, options={"scenario": steady_scenario(0.32, steps=50)})  # cut-in: TH = 8 / 25
    base = env.unwrapped
    assert isinstance(base, FollowingEnv)
    for k, act in enumerate([0.7, -0.2, 0.0, np.nan, np.inf, -0.95, 0.4]):
        vec = base.vector
        pre = runtime.evaluate(SPEC, vec.gap[:1].copy(), vec.v[:1].copy(), vec.v_lead[:1].copy(), [act])
        _obs, _r, _term, _trunc, info = env.step(np.array([act], np.float32))
        cage = info["cage"]
        assert set(cage) == {"brakes", "throttle", "brake", "intervened", "fault"}
        assert set(cage["brakes"]) == {"TH", "TTC"}
        for name, b in cage["brakes"].items():
            assert b == float(pre.cage_brake[name][0])
        assert cage["brake"] == float(pre.brake[0]) == info["brake"]  # the env applied what the cage said
        assert cage["throttle"] == float(pre.throttle[0]) == info["throttle"] == 0.0
        assert cage["intervened"] is True  # TH <= 0.5 early in a cut-in: every action is overridden
        assert cage["fault"] is (not np.isfinite(act))
        if not np.isfinite(act):
            assert cage["brake"] == 1.0
            assert all(b == 1.0 for b in cage["brakes"].values())
        else:
            assert info["policy_action"] == pytest.approx(act)
        if k == 0:
            # TH = 8 / 25 = 0.32 <= 0.5: the TH cage brakes 1; TTC = inf (not closing): 0
            assert cage["brakes"] == {"TH": 1.0, "TTC": 0.0}


def test_cage_wrapper_passes_a_safe_action() -> None:
    """At TH = 2.5 s with the gap not closing no cage demands anything: the policy's
    action passes unchanged, intervened is False."""
    env = make()
    env.reset(seed=0, options={"scenario": steady_scenario(2.5)})
    _obs, _r, _t, _tr, info = env.step(np.array([0.25], np.float32))
    assert info["cage"] == {"brakes": {"TH": 0.0, "TTC": 0.0}, "throttle": 0.25, "brake": 0.0,
                            "intervened": False, "fault": False}
    assert info["throttle"] == 0.25


@pytest.mark.parametrize("seed", [0, 1])
def test_full_throttle_caged_never_collides_raw_does(seed: int) -> None:
    """Full throttle for a whole 5-minute naturalistic episode: under the paper's cage no
    collision (the episode truncates at 7500 steps), without it a collision within 20 s."""
    _obs, rewards, ends = run_env(make(caged=True), seed, full_throttle, 7600)
    assert len(rewards) == 7500 and ends[-1] and not any(ends[:-1])
    raw = make(caged=False)
    raw.reset(seed=seed)
    for _k in range(500):
        _o, _r, term, trunc, info = raw.step(np.ones(1, np.float32))
        if term:
            assert info["collision"] and not trunc
            break
    else:
        pytest.fail("full throttle without the cage did not collide within 20 s")


@pytest.mark.parametrize(("th_s", "v_lead"), [(0.32, 25.0), (2.0, 15.0)], ids=["cut_in", "slower_lead"])
def test_full_throttle_scenarios_caged_vs_raw(th_s: float, v_lead: float) -> None:
    """Scripted: a cut-in at 8 m (TH 0.32 s) and a lead 10 m/s slower at 2 s headway.
    Full throttle collides without the cage and not with it."""
    scen = dataclasses.replace(steady_scenario(th_s, steps=750), v_lead_mps=v_lead)
    _o, r_caged, e_caged = run_env(make(caged=True), 0, full_throttle, 800, {"scenario": scen})
    assert len(r_caged) == 750 and not any(e_caged[:-1])
    raw = make(caged=False)
    raw.reset(seed=0, options={"scenario": scen})
    collided = False
    for _ in range(750):
        _obs, _r, term, _trunc, info = raw.step(np.ones(1, np.float32))
        if term:
            collided = info["collision"]
            break
    assert collided


@pytest.mark.parametrize("caged", [False, True], ids=["raw", "caged"])
def test_step_after_termination_raises(caged: bool) -> None:
    """A collision ends the episode; stepping again without reset raises (no autoreset,
    so nothing after the end is ever recorded as a transition)."""
    env = make(caged=caged)
    env.reset(seed=0, options={"scenario": Scenario(
        name="doomed", description="", duration_s=10, friction=0.5, gap_m=0.5, v_host_mps=30, v_lead_mps=0,
        a_host_mps2=0, profile="acceleration", times_s=(0.0,), values=(0.0,))})
    _o, _r, term, trunc, _i = env.step(np.array([-1.0], np.float32))
    assert term and not trunc
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.array([0.0], np.float32))
    env.reset(seed=1)
    env.step(np.array([0.0], np.float32))  # a reset starts a fresh episode


def test_step_after_truncation_raises() -> None:
    env = FollowingEnv(config=SimConfig(episode_steps=3))
    env.reset(seed=0)
    assert [env.step(np.zeros(1))[3] for _ in range(3)] == [False, False, True]
    with pytest.raises(RuntimeError):
        env.step(np.zeros(1))


def test_cage_wrapper_equals_caged_vector_observations() -> None:
    """CageWrapper(FollowingEnv) arbitrates in the wrapper, VectorFollowing(cage on) in
    its kernel: the same episode, the same observations bit for bit."""
    env = make()
    obs, _ = env.reset(seed=3)
    vec = VectorFollowing(1)
    ov = vec.reset([3])
    assert np.array_equal(obs, ov[0])
    for _ in range(1500):
        obs, _r, term, trunc, _info = env.step(np.ones(1, np.float32))
        ov, _rv, tv, trv, _iv = vec.step(np.ones(1))
        assert np.array_equal(obs, ov[0])
        assert (term, trunc) == (bool(tv[0]), bool(trv[0]))


def test_cage_wrapper_reward_includes_the_cage_penalty() -> None:
    """PAPER.md: r = r_th + r_sc with r_sc = -0.1 on a step where a cage intervenes
    (cageverify.sim.loop, RewardParams.penalty_on defaults to True). The caged gym
    env and the caged vector env drive the same episode, so they must pay the same
    reward; a policy trained through CageWrapper must see the penalty too."""
    env = make()
    env.reset(seed=3)
    vec = VectorFollowing(1)
    vec.reset([3])
    diffs = []
    for k in range(300):
        _obs, r, _term, _trunc, info = env.step(np.ones(1, np.float32))
        _ov, rv, _tv, _trv, iv = vec.step(np.ones(1))
        assert info["cage"]["intervened"] == bool(iv["intervened"][0])
        if float(r) != float(rv[0]):
            diffs.append((k, float(r), float(rv[0]), info["cage"]["intervened"]))
    assert not diffs, f"{len(diffs)} of 300 rewards differ, first (step, wrapper, vector, intervened): {diffs[0]}"


# ---------------------------------------------------------------- batching


def _compare_batch_to_singles(seeds: list[int], policy: Callable[[np.ndarray], np.ndarray], steps: int,
                              cage: bool) -> list[int]:
    """Step VectorFollowing(N) and N VectorFollowing(1) and N FollowingEnv side by side;
    every step's obs, reward, terminated, truncated (and the info arrays) must be
    bit-identical. Returns each episode's length."""
    n = len(seeds)
    batch = VectorFollowing(n, cage_enabled=cage)
    ob = batch.reset(seeds)
    singles = [VectorFollowing(1, cage_enabled=cage) for _ in seeds]
    os1 = [s.reset([sd]) for s, sd in zip(singles, seeds, strict=True)]
    gyms = [make(caged=False) for _ in seeds] if not cage else []
    og = [g.reset(seed=sd)[0] for g, sd in zip(gyms, seeds, strict=False)]
    lengths = [0] * n
    for k in range(steps):
        ob, rb, tb, trb, ib = batch.step(policy(ob))
        for i in range(n):
            if singles[i].done[0]:
                # a finished episode is frozen in the batch: state and obs unchanged, reward 0
                assert rb[i] == 0.0 and not tb[i] and not trb[i]
                assert np.array_equal(ob[i], os1[i][0])
                continue
            os1[i], r1, t1, tr1, i1 = singles[i].step(policy(os1[i]))
            assert np.array_equal(os1[i][0], ob[i]), (k, i)
            assert (r1[0], t1[0], tr1[0]) == (rb[i], tb[i], trb[i]), (k, i)
            for key in ("gap_m", "v_host_mps", "v_lead_mps", "a_host_mps2", "a_lead_mps2", "brake", "throttle"):
                assert i1[key][0] == ib[key][i], (k, i, key)
            lengths[i] = k + 1
            if gyms:
                og[i], rg, tg, trg, _ = gyms[i].step(policy(og[i]))
                assert np.array_equal(og[i], ob[i]) and (rg, tg, trg) == (rb[i], tb[i], trb[i]), (k, i)
        if batch.done.all():
            break
    return lengths


def test_batched_equals_single_idm() -> None:
    """IDM on five naturalistic seeds for 2100 steps: past the lead bank's first block of
    2048 steps, so the per-episode refill is covered too."""
    lengths = _compare_batch_to_singles([11, 22, 33, 44, 55], IDMPolicy(), 2100, cage=True)
    assert lengths == [2100] * 5


def test_batched_equals_single_with_collisions() -> None:
    """Full throttle without the cage: episodes end at different steps; the finished ones
    stay frozen in the batch while the others go on exactly as alone."""
    lengths = _compare_batch_to_singles([0, 1, 2, 3, 4], full_throttle, 1000, cage=False)
    assert len(set(lengths)) > 1 and max(lengths) < 1000


def test_partial_reset_equals_a_fresh_episode() -> None:
    """Resetting one episode of a running batch starts it exactly like a fresh
    VectorFollowing(1) with that seed; the others carry on undisturbed."""
    idm = IDMPolicy()
    batch = VectorFollowing(3)
    ob = batch.reset([1, 2, 3])
    ref = VectorFollowing(3)
    orf = ref.reset([1, 2, 3])
    for _ in range(100):
        ob = batch.step(idm(ob))[0]
        orf = ref.step(idm(orf))[0]
    ob = batch.reset([99], indices=[1])
    fresh = VectorFollowing(1)
    of = fresh.reset([99])
    assert np.array_equal(ob[1], of[0])
    for _ in range(300):
        ob = batch.step(idm(ob))[0]
        orf = ref.step(idm(orf))[0]
        of = fresh.step(idm(of))[0]
        assert np.array_equal(ob[1], of[0])
        assert np.array_equal(ob[[0, 2]], orf[[0, 2]])


@pytest.mark.parametrize("cage", [True, False], ids=["caged", "raw"])
def test_compiled_equals_numpy_backend(cage: bool) -> None:
    """The compiled closed-loop step and its numpy evaluation are bit-identical over 400
    steps of six episodes: actions beyond [-1, 1], NaN and inf actions included, and
    (without the cage) full-throttle collisions."""
    n = 6
    comp = VectorFollowing(n, cage_enabled=cage, backend="compiled")
    nump = VectorFollowing(n, cage_enabled=cage, backend="numpy")
    assert comp._kernel is not None and nump._kernel is None
    oc, on = comp.reset(list(range(n))), nump.reset(list(range(n)))
    assert np.array_equal(oc, on)
    rng = np.random.default_rng(1)
    for k in range(400):
        act = rng.uniform(-1.5, 1.5, n)
        act[rng.random(n) < 0.05] = np.nan
        act[rng.random(n) < 0.02] = np.inf
        if not cage:
            act[:3] = 1.0  # three reckless drivers, so some episodes end in a collision
        rc, rn = comp.step(act), nump.step(act)
        for x, y in zip(rc[:4], rn[:4], strict=True):
            assert np.array_equal(x, y, equal_nan=True), k
        assert rc[4].keys() == rn[4].keys()
        for key in rc[4]:
            assert np.array_equal(rc[4][key], rn[4][key], equal_nan=True), (k, key)
    if not cage:
        assert comp.collided[:3].all()


# ---------------------------------------------------------------- reward


def _holding_throttle(v: float, mu: float = 0.8) -> float:
    """The gas that exactly cancels drag and rolling resistance at v (eq. (1), (3))."""
    k_aero = float(Fraction("0.0002695"))
    resist = k_aero * v * v + 0.012 * 9.81
    drive_max = min(4.0, (110000 / 1500) / max(v, 1.0), mu * 9.81)
    return resist / drive_max


@pytest.mark.parametrize(("th_s", "want"), [(2.0, 1.0), (2.75, 0.75), (1.75, 1 - (0.25 / 1.5) ** 2),
                                            (4.0, 0.0)])
def test_reward_at_a_held_headway(th_s: float, want: float) -> None:
    """r_th = max(0, 1 - ((TH - 2) / 1.5)^2), r_dir = 0 when TH does not move, no cage
    penalty above TH 1.6: about 1 per step at the 2 s target, 1 - (0.75/1.5)^2 = 0.75 at
    2.75 s, 1 - (0.25/1.5)^2 at 1.75 s and 0 beyond 3.5 s. The host holds 25 m/s with the
    gas that cancels its resistance (throttle * 2.933 = 0.2861575), the lead holds 25 m/s."""
    env = FollowingEnv()
    obs, _ = env.reset(seed=0, options={"scenario": steady_scenario(th_s)})
    assert obs[3] == pytest.approx(th_s)
    gas = np.array([_holding_throttle(25.0)])
    total = 0.0
    for _ in range(250):
        obs, r, _t, trunc, _info = env.step(gas)
        assert abs(float(r) - want) < 1e-6
        total += float(r)
    assert trunc
    assert total == pytest.approx(250 * want, abs=1e-4)
    assert obs[3] == pytest.approx(th_s, abs=1e-5)
    assert obs[0] == pytest.approx(25.0, abs=1e-5)
