"""The A2C adversary driving the lead (cageverify.campaign.adversarial): reward, bounds, findings, replay."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest

from cageverify.campaign import adversarial as adv
from cageverify.errors import InputError, InternalError
from cageverify.sim.scenario import load as load_scenario
from cageverify.sim.vector import VectorFollowing

ROOT = Path(__file__).resolve().parents[1]
A2C_FOLLOWER = ROOT / "training" / "baselines" / "a2c" / "seed0" / "policy"
#: short episodes, few of them: a run takes a second or two
SMALL = {"episode_steps": 300, "num_envs": 4}


@dataclass
class FullThrottle:
    """A deliberately weak follower: full gas whatever it sees."""

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return np.ones(len(obs))


def _run(tmp: Path, seed: int = 0, episodes: int = 6, speed: str = "training", **cfg: object) -> dict[str, Any]:
    return adv.adversary_run(FullThrottle(), speed_range=speed, seed=seed, episodes=episodes, out_dir=tmp,
                             config={**SMALL, **cfg})


# ---------------------------------------------------------------- the MDP


def test_reward_is_min_inverse_headway_100_on_hand_states() -> None:
    # gap [m], v_host [m/s], v_lead [m/s] -> TH by hand -> r_A = min(1 / TH, 100)
    gap = np.array([20.0, 0.5, 0.001, 0.0, -1.0, 10.0, 30.0])
    v = np.array([10.0, 10.0, 10.0, 10.0, 5.0, 0.0, 15.0])
    th = adv.time_headway(gap, v, np.full(7, 20.0))
    np.testing.assert_array_equal(th, [2.0, 0.05, 1e-4, 0.0, 0.0, np.inf, 2.0])
    r = adv.adversary_reward(th)
    np.testing.assert_allclose(r, [0.5, 20.0, 100.0, 100.0, 100.0, 0.0, 0.5])
    assert adv.adversary_reward(np.array([0.02]), cap=10.0)[0] == 10.0


def test_action_map_spans_the_configured_envelope() -> None:
    u = np.linspace(-1.5, 1.5, 301)
    a = adv.action_to_accel(u, -6.0, 2.0)
    assert a.min() == -6.0 and a.max() == 2.0  # the envelope, reached, never left (u is clipped)
    assert adv.action_to_accel(np.array([0.0]), -6.0, 2.0)[0] == -2.0  # midpoint
    assert np.all(np.diff(a) >= 0)  # monotone


@pytest.mark.parametrize("speed", ["training", "low"])
def test_governor_keeps_the_lead_in_its_speed_range(speed: str) -> None:
    v_min, v_max = adv.SPEED_RANGES[speed]
    cfg = adv.AdversaryConfig()
    sim = adv.sim_config(cfg, speed)
    assert (sim.lead.v_min_mps, sim.lead.v_max_mps) == (v_min, v_max)
    rng = np.random.default_rng(0)
    v = np.concatenate([rng.uniform(v_min, v_max, 2000), [v_min, v_max, v_min + 1e-3, v_max - 1e-3]])
    u = np.concatenate([rng.uniform(-1, 1, 2000), [-1.0, 1.0, -1.0, 1.0]])
    cmd = adv.lead_command(u, v, cfg, sim)
    dt = float(sim.vehicle.dt_s)
    nxt = v + cmd * dt
    assert np.all(cmd >= cfg.a_min_mps2) and np.all(cmd <= cfg.a_max_mps2)
    assert np.all(nxt >= v_min - 1e-9) and np.all(nxt <= v_max + 1e-9)
    # inside the range, away from its edges, the command is the action's desired value
    inner = (v > v_min + 6 * dt) & (v < v_max - 2 * dt)
    np.testing.assert_array_equal(cmd[inner], adv.action_to_accel(u[inner], -6.0, 2.0))
    # initial states are drawn in the range too
    env = VectorFollowing(64, config=sim)
    env.reset(list(range(64)))
    assert np.all((env.v_lead >= v_min) & (env.v_lead <= v_max))


# ---------------------------------------------------------------- a run, its findings, their replay


def test_weak_follower_collides_and_the_case_replays_exactly(tmp_path: Path) -> None:
    res = _run(tmp_path)
    assert res["episodes"] == 6 and len(res["min_th_s"]) == 6 and len(res["episode_seeds"]) == 6
    assert res["collisions"] >= 1, res["collision"]
    cases = res["cases"]
    assert isinstance(cases, list) and cases
    assert json.loads((tmp_path / "result.json").read_text()) == json.loads(json.dumps(res))
    for case in cases:
        folder = tmp_path / case["path"]
        assert case["kind"] == "collision" and case["min_th_s"] == 0.0
        assert res["collision"][case["episode"]] is True
        scn = load_scenario(folder / "scenario.toml")
        assert scn.profile == "acceleration" and scn.steps(0.04) == case["steps"]
        trace = pq.read_table(folder / "trace.parquet")
        assert trace.num_rows == case["steps"] and trace.column("collision").to_pylist()[-1]
        # the lead never left the speed range, and the scenario holds exactly what was applied
        v_lead = trace.column("v_lead_mps").to_numpy()
        assert v_lead.min() >= 17.0 - 1e-9 and v_lead.max() <= 40.0 + 1e-9
        actions = np.load(folder / "actions.npy")
        np.testing.assert_array_equal(actions, trace.column("action").to_numpy())
        rep = adv.replay_case(folder, policy=FullThrottle())
        assert rep.exact and rep.collided and rep.collision_step == case["steps"] - 1
        assert rep.policy_checked and rep.policy_matches  # numpy follower: batch size changes nothing


def test_findings_are_capped_per_kind(tmp_path: Path) -> None:
    res = _run(tmp_path, episodes=5, max_saved_per_kind=2)
    assert res["collisions"] >= 3
    assert len(res["cases"]) == 2 and len(list((tmp_path / "cases").iterdir())) == 2


def test_tampered_case_does_not_replay(tmp_path: Path) -> None:
    res = _run(tmp_path, episodes=2)
    folder = tmp_path / res["cases"][0]["path"]
    adv.replay_case(folder, check_policy=False)  # intact: replays
    path = folder / "scenario.toml"
    lines = path.read_text().splitlines(keepends=True)
    k = [i for i, line in enumerate(lines) if line.lstrip().startswith("{ t_s =")][25]  # the point of step 25
    t_part, _value = lines[k].split("value = ")
    lines[k] = f"{t_part}value = -5.5 }},\n"
    path.write_text("".join(lines))
    with pytest.raises(InputError, match="does not match its SHA-256"):  # the file is not the one recorded
        adv.replay_case(folder, check_policy=False)
    case_json = folder / "case.json"  # a tamperer who also rewrites the recorded hash: the replay disagrees
    case = json.loads(case_json.read_text())
    case["sha256"]["scenario.toml"] = hashlib.sha256(path.read_bytes()).hexdigest()
    case_json.write_text(json.dumps(case))
    with pytest.raises(InternalError, match="does not replay"):
        adv.replay_case(folder, check_policy=False)


def test_same_seed_same_result_other_seed_differs(tmp_path: Path) -> None:
    a = _run(tmp_path / "a", seed=3, episodes=4)
    b = _run(tmp_path / "b", seed=3, episodes=4)
    c = _run(tmp_path / "c", seed=4, episodes=4)
    assert json.dumps(a) == json.dumps(b)
    assert adv.AdversaryConfig.from_json(a["config"]) == adv.AdversaryConfig.from_json(SMALL)  # it round-trips
    assert a["episode_seeds"] != c["episode_seeds"] and a["adversary_sha256"] != c["adversary_sha256"]
    assert a["min_th_s"] != c["min_th_s"] or a["steps"] != c["steps"]
    for case in a["cases"]:  # the saved files are the same bytes too
        for f in ("scenario.toml", "actions.npy", "trace.parquet"):
            assert (tmp_path / "a" / case["path"] / f).read_bytes() == (tmp_path / "b" / case["path"] / f).read_bytes()


def test_low_speed_range_and_caged_runs(tmp_path: Path) -> None:
    res = _run(tmp_path / "low", speed="low", episodes=2, cage_enabled=True, near_miss_th_s=100.0)
    assert res["v_lead_range_mps"] == [12.0, 30.0] and res["cage_enabled"] is True
    folder = tmp_path / "low" / res["cases"][0]["path"]
    trace = pq.read_table(folder / "trace.parquet")
    assert all(trace.column("cage_enabled").to_pylist())
    v_lead = trace.column("v_lead_mps").to_numpy()
    assert v_lead.min() >= 12.0 - 1e-9 and v_lead.max() <= 30.0 + 1e-9
    assert adv.replay_case(folder, policy=FullThrottle()).exact
    # the initial headway is configurable (lists are JSON's tuples)
    res = _run(tmp_path / "th2", episodes=1, init_headway_s=[2.0, 2.0], near_miss_th_s=100.0)
    scn = load_scenario(tmp_path / "th2" / res["cases"][0]["path"] / "scenario.toml")
    assert scn.gap_m / scn.v_host_mps == pytest.approx(2.0, rel=1e-12)


def test_real_follower_replays_when_the_batch_is_the_same(tmp_path: Path) -> None:
    """The trained A2C follower, loaded by reference: with one episode per round (batch 1, as in
    the replay) its fresh replay matches the saved trace bit for bit."""
    res = adv.run_adversary(str(A2C_FOLLOWER), speed_range="low", seed=0, episodes=1, out_dir=tmp_path,
                            config={"episode_steps": 200, "num_envs": 1, "near_miss_th_s": 100.0})
    assert res["policy"]["sha256"] == json.loads((A2C_FOLLOWER / "policy.json").read_text())["weights_sha256"]
    (case,) = res["cases"]
    assert case["kind"] == "near_miss" and not res["collision"][0]
    rep = adv.replay_case(tmp_path / case["path"])
    assert rep.exact and rep.policy_checked and rep.policy_matches and rep.policy_max_action_diff == 0.0
    # min TH: over every state of the episode, the initial one, each pre-step row and the final one
    folder = tmp_path / case["path"]
    trace = pq.read_table(folder / "trace.parquet")
    final = json.loads(pq.read_metadata(folder / "trace.parquet").metadata[b"cageverify"])["final_state"]
    th_final = adv.time_headway(np.array([final["gap_m"]]), np.array([final["v_host_mps"]]),
                                np.array([final["v_lead_mps"]]))[0]
    want = min(float(np.min(trace.column("th_s").to_numpy())), float(th_final))
    assert res["min_th_s"][0] == want and 0 < want < 100.0


# ---------------------------------------------------------------- bad input


def test_bad_input_is_an_input_error(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="speed range"):
        _run(tmp_path, speed="fast")
    with pytest.raises(InputError, match="unknown adversary config field"):
        _run(tmp_path, wheels=4)
    with pytest.raises(InputError, match="a2c"):
        _run(tmp_path, a2c={"gamma": 2.0})
    with pytest.raises(InputError, match="episodes"):
        _run(tmp_path, episodes=0)
    with pytest.raises(InputError, match="a_min"):
        _run(tmp_path, a_min_mps2=3.0)
    with pytest.raises(InputError, match="init_headway_s"):
        _run(tmp_path, init_headway_s=[2.0, 1.0])
    with pytest.raises(InputError, match="init_headway_s"):
        _run(tmp_path, init_headway_s="wide")
    with pytest.raises(InputError):
        adv.run_adversary(str(tmp_path / "nothing"), speed_range="low", seed=0, episodes=1, out_dir=tmp_path)


# ---------------------------------------------------------------- the figure


def test_plot_adversarial(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    runs = {m: [{"min_th_s": list(rng.uniform(0.2, 2.0, 40))} for _ in range(3)] for m in ("ddpg", "ddpg_sc")}
    out = adv.plot_adversarial(runs, tmp_path / "fig.png", "deep models, v_lead in [17, 40] m/s", smooth=5)
    assert out.stat().st_size > 1000 and out.read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(InputError):
        adv.plot_adversarial({}, tmp_path / "none.png", "empty")
