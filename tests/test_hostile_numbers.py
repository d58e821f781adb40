"""Numbers on the command line and in trace metadata, as an attacker writes them (issue 14).

``Fraction('1e100000000')`` alone takes minutes and ``1e999999999`` pins a core; ``inf``
and ``nan`` pass a range check that only compares. Every numeric option of every command
must refuse such a value in one line naming the option, with exit 2, within seconds.
"""

from __future__ import annotations

import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from tests.badinput import DEADLINE_S
from tests.conftest import REPO, run_cli, stderr_lines

HUGE = "1e999999999"
DIGITS = "1." + "3" * 5000

#: (id, argv, the option the line must name)
CASES = [
    ("at-huge-exponent", ["envelope", "--at", f"v={HUGE},th=2,closing=0,mu=0.8,decel=6"], "--at"),
    ("at-huge-digits", ["envelope", "--at", f"v=25,th={DIGITS},closing=0,mu=0.8,decel=6"], "--at"),
    ("at-inf", ["envelope", "--at", "v=inf,th=2,closing=0,mu=0.8,decel=6"], "--at"),
    ("at-nan", ["envelope", "--at", "v=25,th=nan,closing=0,mu=0.8,decel=6"], "--at"),
    ("friction-huge-exponent", ["rss", "--friction", HUGE], "--friction"),
    ("friction-huge-digits", ["rss", "--friction", DIGITS], "--friction"),
    ("friction-inf", ["rss", "--friction", "0.8,inf"], "--friction"),
    ("knot-step-huge-exponent", ["repair", "--knot-step", f"-{HUGE}"], "--knot-step"),
    ("knot-step-nan", ["repair", "--knot-step", "nan"], "--knot-step"),
    ("horizon-inf", ["envelope", "--horizon", "inf"], "--horizon"),
    ("horizon-nan", ["envelope", "--horizon", "nan"], "--horizon"),
    ("horizon-huge", ["envelope", "--horizon", HUGE], "--horizon"),
    ("timeout-inf", ["prove", "--timeout", "inf"], "--timeout"),
    ("timeout-nan", ["prove", "--timeout", "nan"], "--timeout"),
    ("guard-inf", ["envelope", "--guard", "inf"], "--guard"),
    ("v-max-inf", ["rss", "--v-max", "inf"], "--v-max"),
    ("rlimit-huge", ["prove", "--rlimit", "9" * 5000], "--rlimit"),
    ("time-limit-inf", ["report", "recheck", "--time-limit", "inf"], "--time-limit"),
]


@pytest.mark.parametrize(("argv", "option"), [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_a_hostile_number_is_one_line_naming_its_option(argv: list[str], option: str, tmp_path: Path) -> None:
    t = time.perf_counter()
    proc = run_cli(*argv, cwd=tmp_path, timeout_s=DEADLINE_S)  # a hang is a TimeoutExpired
    lines = stderr_lines(proc)
    assert proc.returncode == 2, (proc.returncode, proc.stdout[-500:], proc.stderr[-1000:])
    assert len(lines) == 1 and option in lines[0], lines
    assert "Traceback" not in proc.stderr
    assert time.perf_counter() - t < DEADLINE_S


TRACE = REPO / "examples" / "cases" / "ddpg_seed0.training.0.collision_00036" / "trace.parquet"


@pytest.mark.parametrize("literal", [HUGE, "1" + "0" * 5000 + ".5", f'"{HUGE}"', '"inf"', "-" + HUGE, "9" * 5000],
                         ids=["huge-exponent", "5000-digit-float", "huge-exponent-string", "inf-string", "minus-huge",
                              "5000-digit-int"])
def test_a_hostile_number_in_trace_metadata_is_one_line(literal: str, tmp_path: Path) -> None:
    meta = pq.read_metadata(TRACE).metadata[b"cageverify"].decode()
    assert '"dt_s": 0.04' in meta
    table = pq.read_table(TRACE)
    bad = tmp_path / "bad trace.parquet"
    edited = meta.replace('"dt_s": 0.04', f'"dt_s": {literal}')
    pq.write_table(table.replace_schema_metadata({b"cageverify": edited.encode()}), bad)
    assert pq.read_metadata(bad).metadata[b"cageverify"].decode() == edited
    t = time.perf_counter()
    proc = run_cli("audit", bad, cwd=tmp_path, timeout_s=DEADLINE_S)
    lines = stderr_lines(proc)
    assert proc.returncode == 2, (proc.returncode, proc.stdout[-500:], proc.stderr[-1000:])
    assert len(lines) == 1 and "bad trace.parquet" in lines[0], lines
    assert time.perf_counter() - t < DEADLINE_S
