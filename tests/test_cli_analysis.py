"""`cageverify rss`, `repair`, `lipschitz` end to end as subprocesses."""

from __future__ import annotations

import json
from pathlib import Path

from tests.conftest import run_cli, stderr_lines

ROOT = Path(__file__).resolve().parents[1]


def test_rss_refutes_the_papers_cage_with_exact_states() -> None:
    proc = run_cli("rss", "--friction", "0.4,0.8", "--v-host-min", "1", "--json")
    assert proc.returncode == 1, proc.stderr
    doc = json.loads(proc.stdout)
    assert [c["verdict"] for c in doc["checks"]] == ["refuted", "refuted"]
    assert all(c["counterexample"] for c in doc["checks"])


def test_repair_writes_a_spec_that_proves_in_full(tmp_path: Path) -> None:
    out = tmp_path / "repaired.toml"
    proc = run_cli("repair", "-o", out)
    assert proc.returncode == 0, proc.stderr
    assert "proved in full" in proc.stdout
    again = run_cli("prove", out, "--json")
    assert again.returncode == 0, again.stderr
    assert {r["verdict"] for r in json.loads(again.stdout)["results"]} == {"proved"}


def test_lipschitz_of_a_shipped_shallow_actor() -> None:
    proc = run_cli("lipschitz", ROOT / "training/runs/shallow_ddpg_sc/seed0/policy", "--samples", "500", "--json",
                   timeout_s=300)
    assert proc.returncode == 0, proc.stderr
    (rep,) = json.loads(proc.stdout)
    assert rep["lipsdp_certified"] is True
    assert rep["sampled"] <= rep["lipsdp"] <= rep["naive"]


def test_analysis_bad_input_is_one_line_and_exit_2(tmp_path: Path) -> None:
    for args, needle in ((["rss", "--friction", "1.5"], "friction"),
                         (["repair", "--knot-step", "0"], "--knot-step"),
                         (["lipschitz", str(tmp_path)], "policy.json")):
        proc = run_cli(*args)
        lines = stderr_lines(proc)
        assert proc.returncode == 2 and len(lines) == 1 and needle in lines[0], (args, proc.stderr)


TOY = ROOT / "tests" / "specs" / "toy"


def test_envelope_at_one_point_refutes_a_never_braking_cage_with_a_replayed_counterexample(tmp_path: Path) -> None:
    proc = run_cli("envelope", TOY / "never_brake.toml", "--at", "v=25,th=2,closing=0,mu=0.8,decel=6",
                   "--horizon", "6", "-o", tmp_path, "--json", timeout_s=300)
    assert proc.returncode == 1, proc.stderr
    doc = json.loads(proc.stdout)
    assert doc["verdict"] == "refuted"
    assert (tmp_path / "counterexample" / "scenario.toml").is_file()
    assert (tmp_path / "counterexample" / "actions.npy").is_file()


def test_envelope_at_one_point_proves_the_full_braking_toy_over_a_short_horizon(tmp_path: Path) -> None:
    proc = run_cli("envelope", TOY / "full_brake_below_10s.toml", "--at", "v=22,th=2,closing=1,mu=0.8,decel=6",
                   "--horizon", "1.6", "-o", tmp_path, timeout_s=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "verdict: proved" in proc.stdout


def test_envelope_at_rest_refutes_the_bundled_cages_by_a_creeping_collision(tmp_path: Path) -> None:
    """At rest TH = TTC = +inf: the paper's cages brake nothing, and a policy at full
    throttle reaches a lead at rest 3 m ahead (``gap=`` instead of ``th=`` at v = 0)."""
    proc = run_cli("envelope", "--at", "v=0,gap=3,closing=0,mu=0.8,decel=6", "--horizon", "30", "-o", tmp_path,
                   "--json", timeout_s=300)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    doc = json.loads(proc.stdout)
    assert doc["verdict"] == "refuted" and doc["replay"]["collided"]
    assert (tmp_path / "counterexample" / "scenario.toml").is_file()


def test_envelope_bad_point_is_one_line_and_exit_2(tmp_path: Path) -> None:
    proc = run_cli("envelope", "--at", "v=25,th=2", "-o", tmp_path)
    lines = stderr_lines(proc)
    assert proc.returncode == 2 and len(lines) == 1 and "missing closing, mu, decel" in lines[0], proc.stderr
