"""The CLI's one mapping of outcomes to exit codes (cli.common.exit_code) agrees with the
library's: a record's verdict comes from the library (records, report.builder.EXIT_CODE),
and `report recheck` compares the re-run's exit code with it. And the CLI imports nothing
heavy until a command runs."""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
from types import SimpleNamespace
from typing import Any, cast

import pytest

from cageverify import evidence as ev
from cageverify.analysis.rss import RssSweep
from cageverify.cli.common import exit_code
from cageverify.prover import ProofReport
from cageverify.prover.engine import ProofVerdict
from cageverify.report.builder import EXIT_CODE
from tests.conftest import REPO

#: every multiset of up to three prover verdicts
VERDICT_SETS = [list(c) for n in range(4) for c in itertools.combinations_with_replacement(list(ProofVerdict), n)]


@pytest.mark.parametrize("verdicts", VERDICT_SETS, ids=lambda vs: "+".join(v.value for v in vs) or "none")
def test_prove_and_envelope_exit_like_a_proof_report(verdicts: list[ProofVerdict]) -> None:
    report = ProofReport("x", "0" * 64, "x.toml", tuple(cast(Any, SimpleNamespace(verdict=v)) for v in verdicts))
    assert exit_code(verdicts) == exit_code(v.value for v in verdicts) == report.exit_code


@pytest.mark.parametrize("verdicts", VERDICT_SETS, ids=lambda vs: "+".join(v.value for v in vs) or "none")
def test_rss_exits_like_its_sweep(verdicts: list[ProofVerdict]) -> None:
    sweep = SimpleNamespace(checks=[SimpleNamespace(verdict=v) for v in verdicts])
    assert exit_code(verdicts, undecided_outweighs_finding=True) == RssSweep.exit_code.fget(sweep)  # type: ignore[attr-defined]


@pytest.mark.parametrize("verdict", list(ev.Verdict))
def test_an_evidence_verdict_exits_as_report_recheck_expects(verdict: ev.Verdict) -> None:
    assert exit_code([verdict]) == EXIT_CODE[verdict]
    assert ev.Verdict.from_exit_code(exit_code([verdict])) is verdict


def test_checks_that_held_or_not() -> None:
    assert exit_code([]) == 0 and exit_code([True, True]) == 0
    assert exit_code([True, False]) == 1
    assert exit_code([False, "inconclusive"]) == 1 and exit_code([True, "inconclusive"]) == 3
    assert exit_code([False, "error"]) == 3
    with pytest.raises(ValueError, match="not an outcome"):
        exit_code(["maybe"])


HEAVY = ("numpy", "z3", "torch", "reportlab", "matplotlib", "pyarrow", "rich", "pydantic", "cageverify.spec",
         "cageverify.evidence", "cageverify.records", "cageverify.report", "cageverify.prover",
         "cageverify.analysis", "cageverify.campaign", "cageverify.sim", "cageverify.train")


def test_importing_the_cli_loads_nothing_heavy() -> None:
    """Every command imports what it uses when it runs: `import cageverify.cli` is typer,
    the standard library, cageverify.errors and cageverify.io (bench/bench_cli_startup.py
    has the times)."""
    code = ("import json, sys, cageverify.cli; "
            f"print(json.dumps(sorted(m for m in sys.modules if m.startswith({HEAVY!r}))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, check=True,
                         timeout=60, env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"})
    assert json.loads(out.stdout) == []
