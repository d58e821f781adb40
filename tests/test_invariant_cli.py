"""`cageverify invariant`: the unbounded question from the command line, its exit codes and its file."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "cageverify.cli", "invariant", *args], capture_output=True, text=True,
                          cwd=ROOT, timeout=600)


def test_proved_forever_exits_0_and_refuted_at_rest_exits_1(tmp_path: Path) -> None:
    out = tmp_path / "always.json"
    r = _cli("tests/specs/toy/always_brake.toml", "--frictions", "0.8", "--decels", "6", "-o", str(out))
    assert r.returncode == 0, r.stderr
    assert "proved" in r.stdout and "by parts" in r.stdout and "no collision, ever" in r.stdout
    (row,) = json.loads(out.read_text())
    assert row["verdict"] == "proved" and row["lead_decel_mps2"] == "6" and row["friction"] == "4/5"
    r = _cli("kuutti2021", "--frictions", "0.8", "--decels", "6", "--json")
    assert r.returncode == 1, r.stderr
    (row,) = json.loads(r.stdout)
    assert row["verdict"] == "refuted" and row["counterexample"]["v"] == "0"  # the paper's cage, blind at rest


def test_bad_input_is_one_line_and_exit_2() -> None:
    for args, needle in ((["--frictions", "0.8,x"], "--frictions"), (["--margin", "abc"], "--margin"),
                         (["--frictions", "3"], "friction")):
        r = _cli("tests/specs/toy/always_brake.toml", *args)
        assert r.returncode == 2, (args, r.stderr)
        assert needle in r.stderr and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
