"""A learned policy in the loop (cageverify.analysis.bmc.policy, envelope --policy).

Known answers with policies whose network is a constant: one that always brakes
(tanh(-10)) behind a cage that never brakes is proved over 10 s from the issue's cell,
as the always-braking cage is; one at full throttle is refuted, the counterexample
replaying both as recorded actions and with the policy itself driving. The shipped
deep (LSTM) actors are refused with a one-line reason naming the card; the grid with a
policy is refused until it runs."""

from __future__ import annotations

import json
import subprocess
import sys
from fractions import Fraction
from pathlib import Path

import pytest
import torch

from cageverify.analysis.bmc import BmcConfig, InitialBox, LeadBounds
from cageverify.analysis.bmc.policy import bmc_policy
from cageverify.prover.engine import ProofVerdict
from cageverify.train.export import LoadedPolicy
from cageverify.train.nets import Actor

ROOT = Path(__file__).resolve().parents[1]
BOX = InitialBox(v_host_mps=(Fraction(25), Fraction(25)), time_headway_s=(Fraction(2), Fraction(2)))
LEAD = LeadBounds(Fraction(-6), Fraction(2))


def _constant_policy(bias: float) -> LoadedPolicy:
    actor = Actor("shallow", hidden=4)
    with torch.no_grad():
        for prm in actor.parameters():
            prm.zero_()
        actor.head.bias.fill_(bias)
    return LoadedPolicy(actor, {"name": f"constant{bias:+g}", "window": 1, "weights_sha256": f"test{bias}"})


def test_a_braking_policy_behind_a_cage_that_never_brakes_is_proved(never_brake) -> None:
    got = bmc_policy(never_brake, BOX, Fraction(4, 5), _constant_policy(-10.0), lead=LEAD,
                     config=BmcConfig(cem_rounds=1))
    assert got.verdict is ProofVerdict.PROVED and got.method == "zonotope", got.reason
    assert got.policy is not None and got.policy["name"] == "constant-10"
    assert "the policy constant-10 driving" in got.statement


def test_a_throttling_policy_is_refuted_and_replays_with_the_policy_itself(never_brake, tmp_path: Path) -> None:
    box = InitialBox(v_host_mps=(Fraction(20), Fraction(20)), gap_m=(Fraction(30), Fraction(30)))
    got = bmc_policy(never_brake, box, Fraction(4, 5), _constant_policy(10.0), lead=LEAD,
                     config=BmcConfig(cem_rounds=2, zonotope_runs=1), replay_dir=tmp_path)
    assert got.verdict is ProofVerdict.REFUTED and got.method == "cem"
    assert got.replay is not None and got.replay.collided and got.replay.certified is True
    assert got.stats["policy_replay"]["collided"] is True
    assert (tmp_path / "counterexample.json").exists()
    doc = got.to_json()
    assert doc["policy"]["name"] == "constant+10" and doc["cage"] is True


def test_the_uncaged_loop_is_asked_without_the_cage(always_brake) -> None:
    """The always-braking cage would save a throttling policy; with the cage off it does not."""
    box = InitialBox(v_host_mps=(Fraction(20), Fraction(20)), gap_m=(Fraction(30), Fraction(30)))
    on = bmc_policy(always_brake, box, Fraction(4, 5), _constant_policy(10.0), lead=LEAD,
                    config=BmcConfig(cem_rounds=1, horizon_steps=150))
    off = bmc_policy(always_brake, box, Fraction(4, 5), _constant_policy(10.0), cage=False, lead=LEAD,
                     config=BmcConfig(cem_rounds=2, zonotope_runs=1, horizon_steps=150))
    assert on.verdict is ProofVerdict.PROVED
    assert off.verdict is ProofVerdict.REFUTED and off.cage is False


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "cageverify.cli", *args], capture_output=True, text=True, cwd=ROOT,
                          timeout=600)


@pytest.mark.parametrize("args,needle", [
    (["--at", "v=20,th=3,closing=0,mu=1,decel=3", "--policy", "training/runs/ddpg_sc/seed0/policy"],
     "ddpg_sc/seed0/policy/policy.json: architecture: the deep actor reads an 8-step window through an LSTM"),
    (["--no-cage"], "--no-cage: the cage can be taken off only with a policy in the loop"),
    (["--policy", "training/runs/ddpg_sc/seed0/policy", "--speeds", "20"], "the deep actor reads an 8-step window"),
    (["--speeds", "20,x"], "--speeds"),
    (["--at", "v=20,th=3,closing=0,mu=0.4:1,decel=3"], "--at mu: takes one value, not a range"),
    (["--at", "v=20,th=3,closing=0,mu=1,decel=3,a=1,a=2"], "--at a: given twice"),
])
def test_bad_policy_queries_get_one_line_and_exit_2(args: list[str], needle: str, tmp_path: Path) -> None:
    r = _cli("envelope", *args, "-o", str(tmp_path / "out"))
    assert r.returncode == 2, r.stderr
    assert needle in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_a_range_cell_from_the_cli_is_proved_as_a_whole(tmp_path: Path) -> None:
    r = _cli("envelope", "tests/specs/toy/always_brake.toml", "--at", "v=24.5:25.5,th=2,closing=0,mu=0.8,decel=6",
             "--horizon", "4", "--json", "-o", str(tmp_path / "out"))
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["verdict"] == "proved" and doc["box"]["v_host_mps"] == ["49/2", "51/2"]


def test_a_range_of_lead_braking_limits_is_its_hardest(tmp_path: Path) -> None:
    """decel=3:6: the lead may brake down to any limit in [3, 6], i.e. accelerations in
    [-6, 2] (the union over the range), so the cell is asked at the hardest limit."""
    r = _cli("envelope", "tests/specs/toy/always_brake.toml", "--at", "v=24.5:25.5,th=2,closing=0,mu=0.8,decel=3:6",
             "--horizon", "4", "--json", "-o", str(tmp_path / "out"))
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["verdict"] == "proved" and doc["lead"] == {"a_min_mps2": "-6", "a_max_mps2": "2"}
