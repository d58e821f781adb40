"""The envelope as shards (cageverify.shards): the same cells whatever the shard size,
backend or jobs; resumable; the cages and the policy travel in the shard; a learned
policy in the loop over a grid, with the cage on and off.

The specs are the toy cages of tests/specs/toy (answers by hand in tests/test_bmc.py).
"""

from __future__ import annotations

import json
import shutil
from fractions import Fraction
from pathlib import Path
from typing import Any

import pytest

from cageverify import shards
from cageverify import spec as specmod
from cageverify.analysis.bmc import BmcConfig, BmcInputError
from cageverify.analysis.envelope import EnvelopeGrid, render_summary, run_envelope
from cageverify.analysis.envelope.run import spec_from_json, spec_json
from cageverify.prover.engine import ProofVerdict
from cageverify.sim.rollout import rollout
from cageverify.train.export import load_policy
from tests.conftest import REPO, SPECS_DIR

TOY = SPECS_DIR / "toy"
CFG = BmcConfig(horizon_steps=40, z3_rlimit=500_000)
SHALLOW = REPO / "training" / "runs" / "shallow_ddpg_sc" / "seed0" / "policy"


def mixed_grid() -> EnvelopeGrid:
    """4 box cells, 20-25 m/s, closing 0-2 m/s: for the TH <= 10 s full-braking cage the
    1.5-2 s boxes are proved (test_envelope's proving grid), the 0.25-0.75 s box too with
    the lead braking at 6 m/s^2, and not within the budgets with the lead braking at
    mu g (9 m/s^2 asked, capped at 7.85): a mix of methods and of verdicts."""
    return EnvelopeGrid(v_host_mps=(Fraction(45, 2),), time_headway_s=(Fraction(1, 2), Fraction(7, 4)),
                        closing_mps=(1,), friction=(Fraction(4, 5),), lead_decel_mps2=(6, 9),
                        half_widths=(Fraction(5, 2), Fraction(1, 4), Fraction(1)))


def _cells(res: Any) -> list[dict[str, Any]]:
    return [c.to_json() | {"seconds": 0} for c in res.cells]


def test_the_cages_travel_exactly() -> None:
    for path in [*sorted(TOY.glob("*.toml")), REPO / "cageverify" / "specs" / "kuutti2021.toml"]:
        spec = specmod.load(path)
        back = spec_from_json(json.loads(json.dumps(spec_json(spec))))
        assert back == spec and back.content_digest == spec.content_digest


def test_shard_size_and_jobs_do_not_change_a_cell(tmp_path: Path) -> None:
    spec = specmod.load(TOY / "full_brake_below_10s.toml")
    runs = {name: run_envelope(spec, grid=mixed_grid(), config=CFG, cache_dir=tmp_path / name, jobs=jobs,
                               shard_cells=size)
            for name, jobs, size in (("one", 1, 4), ("each", 1, 1), ("two-jobs", 2, 1))}
    first = _cells(runs["one"])
    assert [c["verdict"] for c in first] == ["proved", "proved", "unknown", "proved"]
    assert all(_cells(r) == first for r in runs.values())
    assert len({r.digest for r in runs.values()}) == 1  # the plan is not part of what a cell means


@pytest.mark.slow
def test_ray_gives_the_same_cells(tmp_path: Path) -> None:
    pytest.importorskip("ray")
    spec = specmod.load(TOY / "full_brake_below_10s.toml")
    local = run_envelope(spec, grid=mixed_grid(), config=CFG, cache_dir=tmp_path / "local", jobs=1)
    on_ray = run_envelope(spec, grid=mixed_grid(), config=CFG, cache_dir=tmp_path / "ray", jobs=2, backend="ray")
    assert _cells(on_ray) == _cells(local)


def test_finished_shards_are_kept_until_the_grid_is_done(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    spec = specmod.load(TOY / "never_brake.toml")
    grid = mixed_grid()

    class Stop(Exception):
        pass

    def stop(done: int, total: int) -> None:
        if done >= 2:
            raise Stop

    with pytest.raises(Stop):
        run_envelope(spec, grid=grid, config=CFG, cache_dir=tmp_path, shard_cells=1, progress=stop)
    (folder,) = tmp_path.glob("envelope-*.shards")
    assert len(list((folder / "shards").glob("*.json"))) == 2
    seen: list[int] = []
    res = run_envelope(spec, grid=grid, config=CFG, cache_dir=tmp_path, shard_cells=1,
                       progress=lambda d, t: seen.append(d))
    assert seen[0] == 2 and seen[-1] == 4 and len(res.cells) == 4
    assert not folder.exists() and len(list(tmp_path.glob("envelope-*.json"))) == 1
    # a finished shard computed by other code is run again (shards.py's digest), never reused
    with pytest.raises(Stop):
        run_envelope(spec, grid=grid, config=CFG, cache_dir=tmp_path / "again", shard_cells=1, progress=stop)
    (folder,) = (tmp_path / "again").glob("envelope-*.shards")
    doc = json.loads(next((folder / "shards").glob("*.json")).read_text())
    key = doc["key"]
    doc["digest"] = "0" * 64
    (folder / "shards" / f"{key}.json").write_text(json.dumps(doc))
    ran: list[str] = []
    orig = shards.execute

    def spy(task: str, params: dict[str, Any]) -> Any:
        ran.append(str(params["cells"]))
        return orig(task, params)

    monkeypatch.setattr(shards, "execute", spy)  # jobs=1 runs the shards in this process
    run_envelope(spec, grid=grid, config=CFG, cache_dir=tmp_path / "again", shard_cells=1)
    assert len(ran) == 3  # the tampered one and the two never run


def test_bad_arguments_are_one_line_errors(tmp_path: Path) -> None:
    spec = specmod.load(TOY / "never_brake.toml")
    with pytest.raises(BmcInputError, match="shard_cells"):
        run_envelope(spec, grid=mixed_grid(), config=CFG, cache_dir=tmp_path, shard_cells=0)
    with pytest.raises(shards.CampaignError, match="unknown backend"):
        run_envelope(spec, grid=mixed_grid(), config=CFG, cache_dir=tmp_path, backend="slurm")


# ------------------------------------------------------------------ a policy over a grid


def throttle_policy(folder: Path) -> Path:
    """A shipped-format policy folder whose shallow actor always asks full throttle."""
    import torch

    from cageverify.train.config import TrainConfig
    from cageverify.train.export import export_policy
    from cageverify.train.nets import Actor

    actor = Actor("shallow", hidden=4)
    with torch.no_grad():
        for prm in actor.parameters():
            prm.zero_()
        actor.head.bias.fill_(10.0)
    return export_policy(actor, TrainConfig(name="throttle", architecture="shallow", hidden=4), "0" * 64, folder,
                         onnx=False)


def test_a_policy_in_the_loop_over_a_grid(tmp_path: Path) -> None:
    """A throttling policy, 30 m behind at 20 m/s: the always-braking cage saves it (proved
    by the zonotope with the policy's network in the loop), without the cage it collides
    (the lead's search), and the collision replays with the policy itself driving."""
    spec = specmod.load(TOY / "always_brake.toml")
    grid = EnvelopeGrid(v_host_mps=(20,), time_headway_s=(Fraction(3, 2),), closing_mps=(0,),
                        friction=(Fraction(4, 5),), lead_decel_mps2=(6,), cells="point")
    folder = throttle_policy(tmp_path / "throttle")
    cfg = BmcConfig(horizon_steps=150, zonotope_runs=1, cem_rounds=2)
    caged = run_envelope(spec, grid=grid, config=cfg, cache_dir=tmp_path / "c", policy=folder,
                         out_dir=tmp_path / "caged")
    bare = run_envelope(spec, grid=grid, config=cfg, cache_dir=tmp_path / "c", policy=folder, cage=False,
                        out_dir=tmp_path / "bare")
    adversary = run_envelope(spec, grid=grid, config=cfg, cache_dir=tmp_path / "c")
    assert len({caged.digest, bare.digest, adversary.digest}) == 3
    assert caged.policy is not None and caged.policy["path"] == str(folder) and caged.cage and not bare.cage
    doc = json.loads((tmp_path / "bare" / "envelope.json").read_text())
    assert doc["policy"]["sha256"] == caged.policy["sha256"] and doc["cage"] is False
    assert caged.cells[0].verdict is ProofVerdict.PROVED and caged.cells[0].method == "zonotope"
    cell = bare.cells[0]
    assert cell.verdict is ProofVerdict.REFUTED and cell.method == "cem" and cell.certified is True
    assert cell.counterexample is not None
    again = rollout(load_policy(folder), scenarios=[cell.counterexample.scenario()], spec=spec,
                    cage_enabled=False)[0]
    assert again.collided
    assert (tmp_path / "bare" / "counterexamples" / "cell0000" / "scenario.toml").is_file()
    assert f"{folder} driving, the {spec.name} cage on" in render_summary(caged)
    assert "cage OFF" in render_summary(bare) and "any policy" in render_summary(adversary)


def test_a_policy_that_changed_on_disk_is_refused(tmp_path: Path) -> None:
    """A shard loads the policy by path and checks its fingerprint against the one the
    run started with: another model put in its place is refused, never verified."""
    from cageverify.analysis.envelope.run import _load_policy, policy_identity

    copy = tmp_path / "policy"
    shutil.copytree(SHALLOW, copy)
    ident = policy_identity(copy)
    assert _load_policy(ident).fingerprint() == ident["sha256"]
    shutil.rmtree(copy)
    shutil.copytree(SHALLOW.parent.parent / "seed1" / "policy", copy)
    with pytest.raises(BmcInputError, match="changed on disk"):
        _load_policy(ident)
