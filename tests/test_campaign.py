"""Campaigns: the shipped naturalistic set, shards, resume, and backends that agree bit for bit."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import pytest

from cageverify import shards
from cageverify.campaign import naturalistic, policies
from cageverify.errors import InputError
from cageverify.paper import PAPER_TABLE3
from cageverify.spec import resolve

ROOT = Path(__file__).resolve().parents[1]
DDPG_SC = ROOT / "training" / "runs" / "ddpg_sc" / "seed0" / "policy"


# ----------------------------------------------------------------- the fixed set

def test_the_shipped_set_is_the_papers_120_five_minute_scenarios() -> None:
    rows = naturalistic.load_set()
    assert len(rows) == 120 and len({r["seed"] for r in rows}) == 120
    assert all(0.4 <= r["friction"] <= 1.0 and 17.0 <= r["v_lead_mps"] <= 40.0 for r in rows)
    # emergency braking about once an hour: 10 h of driving
    assert 3 <= sum(r["emergency_brakings"] for r in rows) <= 20
    naturalistic.verify_set(rows)  # the simulator still makes the same episodes of the seeds


def test_a_drifted_set_is_caught() -> None:
    rows = [dict(r) for r in naturalistic.load_set()[:3]]
    rows[1]["lead_sha256"] = "0" * 64
    with pytest.raises(naturalistic.ScenarioSetError, match=r"scenario\[1\]\.lead_sha256"):
        naturalistic.verify_set(rows)


def test_the_set_file_is_what_its_generator_writes() -> None:
    seeds = [r["seed"] for r in naturalistic.load_set()]
    text = (ROOT / "cageverify" / "campaigns" / "naturalistic.toml").read_text()
    assert naturalistic.render_set(seeds) == text


# ----------------------------------------------------------------- references

def test_policy_references() -> None:
    r = policies.parse(str(DDPG_SC))
    assert r.label == "ddpg_sc/seed0"
    assert policies.parse("mine=idm") == policies.PolicyRef("mine", "idm")
    with pytest.raises(InputError, match="no such policy"):
        policies.load("nowhere/policy")
    with pytest.raises(InputError, match="empty policy reference"):
        policies.parse("x=")


# ----------------------------------------------------------------- shards

CALLS: list[str] = []


def count_task(params: dict[str, Any], work: Path) -> dict[str, Any]:
    CALLS.append(params["name"])
    (work / "sub").mkdir()
    (work / "sub" / "f.txt").write_text(params["name"])
    return {"name": params["name"], "twice": 2 * params["x"]}


def _plan(n: int, x: int = 1) -> list[shards.Shard]:
    return [shards.Shard(f"s{i}", "tests.test_campaign:count_task", {"name": f"s{i}", "x": x + i})
            for i in range(n)]


def test_shards_gather_results_and_files(tmp_path: Path) -> None:
    CALLS.clear()
    res = shards.run(_plan(3), tmp_path)
    assert res == [{"name": "s0", "twice": 2}, {"name": "s1", "twice": 4}, {"name": "s2", "twice": 6}]
    assert (tmp_path / "s1" / "sub" / "f.txt").read_text() == "s1"
    assert CALLS == ["s0", "s1", "s2"]


def test_an_interrupted_campaign_resumes_from_its_finished_shards(tmp_path: Path) -> None:
    CALLS.clear()

    def stop_after_two(done: int, total: int, key: str) -> None:
        if done == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        shards.run(_plan(4), tmp_path, progress=stop_after_two)
    assert CALLS == ["s0", "s1"]
    seen: list[tuple[int, str]] = []
    res = shards.run(_plan(4), tmp_path, progress=lambda d, t, k: seen.append((d, k)))
    assert CALLS == ["s0", "s1", "s2", "s3"], "finished shards are not run again"
    assert seen[0] == (2, "(resumed)") and [r["name"] for r in res] == ["s0", "s1", "s2", "s3"]
    # a torn result file (crash while writing) is run again, not trusted
    (tmp_path / "shards" / "s3.json").write_text("{")
    shards.run(_plan(4), tmp_path)
    assert CALLS[-1] == "s3" and len(CALLS) == 5


def test_a_folder_of_another_campaign_is_refused(tmp_path: Path) -> None:
    shards.run(_plan(2), tmp_path)
    with pytest.raises(shards.CampaignError, match="different campaign"):
        shards.run(_plan(2, x=5), tmp_path)
    CALLS.clear()
    assert shards.run(_plan(2, x=5), tmp_path, fresh=True)[0]["twice"] == 10
    assert CALLS == ["s0", "s1"]


def test_bad_backend_and_jobs(tmp_path: Path) -> None:
    with pytest.raises(shards.CampaignError, match="unknown backend"):
        shards.run(_plan(1), tmp_path, backend="slurm")
    with pytest.raises(shards.CampaignError, match="at least 1"):
        shards.run(_plan(1), tmp_path, jobs=0)


# ----------------------------------------------------------------- the naturalistic campaign

def _digest_tree(root: Path) -> dict[str, str]:
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.mark.slow
def test_backends_agree_bit_for_bit(tmp_path: Path) -> None:
    spec = resolve(None)
    refs = [policies.parse("idm"), policies.parse(str(DDPG_SC))]
    trees = {}
    for name, kw in {"inline": {"jobs": 1}, "processes": {"jobs": 2},
                     "ray": {"backend": "ray", "jobs": 2}}.items():
        out = tmp_path / name
        # one 5-minute episode per policy: two shards, one per policy, so two workers share the plan
        rows = naturalistic.evaluate(refs, spec, out, episodes=1, shard_size=1, **kw)  # type: ignore[arg-type]
        assert [r["episodes"] for r in rows] == [1, 1]
        trees[name] = _digest_tree(out)
    assert trees["inline"] == trees["processes"] == trees["ray"]
    assert any(k.endswith(".parquet") for k in trees["inline"]), "traces are part of the comparison"


@pytest.mark.slow
def test_naturalistic_table_and_audits(tmp_path: Path) -> None:
    spec = resolve(None)
    rows = naturalistic.evaluate([policies.parse("idm")], spec, tmp_path, episodes=2, shard_size=2)
    (r,) = rows
    assert r["paper_column"] == "ipg_driver" and r["paper"] == PAPER_TABLE3["ipg_driver"]
    assert r["audit"] == {"traces": 2, "clean": 2, "violations": {}}
    from cageverify.trace import read_meta

    trace = next(tmp_path.glob("*/traces/*.parquet"))
    assert read_meta(trace)["spec"]["toml"] == spec_text(spec), "a trace carries its spec: audit needs no --spec"
    assert sum(r["th_histogram"]["counts"]) == r["steps"]
    md = (tmp_path / "table.md").read_text()
    assert "| min TH [s] |" in md and "(1.046)" in md  # ours beside the paper's
    doc = json.loads((tmp_path / "table.json").read_text())
    assert doc["set_sha256"] == naturalistic.set_sha256()
    csv = (tmp_path / "table.csv").read_text().splitlines()
    assert csv[0].startswith("policy,paper_column,metric") and len(csv) == 1 + 7
    # a policy whose weights change after planning is refused inside the shard
    plan = naturalistic.shard_list([policies.parse("idm")], spec, episodes=1, shard_size=1)
    plan[0].params["policy_sha256"] = "f" * 64
    with pytest.raises(InputError, match="policy changed"):
        naturalistic.run_shard(plan[0].params, tmp_path / "w")


def spec_text(spec: object) -> str:
    return Path(spec.source).read_text(encoding="utf-8")  # type: ignore[attr-defined]


def test_table3_of_hand_made_episodes() -> None:
    eps = [{"min_gap_m": 5.0, "mean_gap_m": 50.0, "max_v_rel_mps": 3.0, "mean_v_rel_mps": 0.1, "min_th_s": 1.0,
            "mean_th_s": 2.0, "collided": False},
           {"min_gap_m": 0.0, "mean_gap_m": 30.0, "max_v_rel_mps": 9.0, "mean_v_rel_mps": 0.3, "min_th_s": 0.0,
            "mean_th_s": 1.0, "collided": True}]
    assert naturalistic.table3(eps) == {"min_gap_m": 0.0, "mean_gap_m": 40.0, "max_v_rel_mps": 9.0,
                                        "mean_v_rel_mps": pytest.approx(0.2), "min_th_s": 0.0, "mean_th_s": 1.5,
                                        "collisions": 1}


def test_a_campaign_grows_by_new_shards_without_rerunning_the_old(tmp_path: Path) -> None:
    shards.run(_plan(2), tmp_path)
    CALLS.clear()
    grown = [*_plan(2), shards.Shard("extra", "tests.test_campaign:count_task", {"name": "extra", "x": 7})]
    assert shards.run(grown, tmp_path)[-1] == {"name": "extra", "twice": 14}
    assert CALLS == ["extra"]


def test_results_of_other_code_are_not_reused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    CALLS.clear()
    shards.run(_plan(2), tmp_path)
    doc = json.loads((tmp_path / "campaign.json").read_text())
    assert doc["code_sha256"] == shards.code_digest()
    monkeypatch.setattr(shards, "code_digest", lambda *a: "another build")
    shards.run(_plan(2), tmp_path)
    assert CALLS == ["s0", "s1", "s0", "s1"], "shards computed by other code are run again"
