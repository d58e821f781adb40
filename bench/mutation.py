"""Mutation adequacy of the property suites: would they catch real bugs?

Applies a catalogue of mutants to the rule evaluator and the arbitration
(``cageverify/rules.py``, ``cageverify/ops.py``), one at a time, and runs
``property_tests/`` against each. It prints every mutant with its verdict and
the mutation score (killed / (killed + survived)).

The working tree is never written to: each run copies ``cageverify/`` and
``property_tests/`` into a fresh temporary directory, applies one exact source
replacement there (the target text must occur exactly once, or the script
stops with exit code 2), and runs pytest in that directory with the copy first
on ``PYTHONPATH``; ``property_tests/conftest.py`` checks (via
``CAGEVERIFY_EXPECT_PACKAGE_DIR``) that the copy is what got imported.

Verdicts: *killed* (pytest exit 1 with at least one failing test), *survived*
(exit 0), *broken* (the mutant did not even run: a collection or import error,
only setup errors, or no tests; not counted in the score, but not a success
either), *timeout* (counted as killed: the suites did not finish).

Before the mutants, the unmutated copy is run in full. Tests that fail there
(a real bug in cageverify that a suite already reports) are deselected from
the mutant runs and listed, so that they cannot "kill" every mutant.

    .venv/bin/python bench/mutation.py                 # every mutant
    .venv/bin/python bench/mutation.py --fast --jobs 2 # the CI subset
    .venv/bin/python bench/mutation.py --list

Exit codes: 0 every selected mutant killed, 1 some survived or were broken,
2 bad usage or a target text not found exactly once, 3 the harness itself
failed (the unmutated suites did not run, or the wrong cageverify was imported).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = "cageverify"
SUITES = "property_tests"
#: property suites that do not exercise the rules every mutant changes (rules.py): the
#: closed-loop verdict-order suite decides BMC queries for a minute and cannot kill one
NOT_ABOUT_THE_RULES = ["property_tests/test_60_verdict_order.py"]
PROFILE = "mutation"  # registered in property_tests/conftest.py


@dataclass(frozen=True)
class Mutant:
    name: str
    file: str  # inside cageverify/
    old: str
    new: str
    what: str
    fast: bool = False  # in the --fast subset run by CI


CATALOGUE: tuple[Mutant, ...] = (
    # ---------------------------------------------------------------- arbitration (rules.py)
    Mutant("max-to-min", "rules.py",
           "reduce(ops.maximum, cage_brakes)",
           "reduce(ops.minimum, cage_brakes)",
           "the arbiter takes the smallest cage demand instead of the largest", fast=True),
    Mutant("cage-dropped", "rules.py",
           "arbitrate(ops, list(brakes.values()), action, fault)",
           "arbitrate(ops, list(brakes.values())[:1], action, fault)",
           "only the first cage takes part in the maximum"),
    Mutant("fault-not-intervening", "rules.py",
           "ops.or_(fault, ops.lt(b_pi, demand))",
           "ops.lt(b_pi, demand)",
           "a fault no longer forces the override (NaN action passes)"),
    Mutant("tie-intervenes", "rules.py",
           "ops.lt(b_pi, demand)",
           "ops.le(b_pi, demand)",
           "a demand equal to b_pi overrides the policy (transparency lost at ties)"),
    Mutant("throttle-kept", "rules.py",
           "throttle = ops.where(intervened, zero,",
           "throttle = ops.where(ops.and_(intervened, ops.not_(intervened)), zero,",
           "the policy's gas is kept while the cage brakes", fast=True),
    Mutant("action-unchanged", "rules.py",
           "applied = ops.where(intervened, ops.neg(brake), a)",
           "applied = action",
           "the policy's raw action is returned unchanged as the applied command"),
    Mutant("no-saturation", "rules.py",
           "ops.minimum(ops.maximum(action, ops.neg(one)), one)",
           "action",
           "actions outside [-1, 1] are not saturated"),
    Mutant("policy-brake-sign", "rules.py",
           "ops.maximum(ops.neg(a), zero)",
           "ops.maximum(a, zero)",
           "the policy's brake is read from its gas"),
    Mutant("negative-zero-pedal", "rules.py",
           "b_pi = ops.add(ops.maximum(ops.neg(a), zero), zero)",
           "b_pi = ops.maximum(ops.neg(a), zero)",
           "the policy brake is not normalised to +0 (numpy and torch disagree on max(-0, +0))"),
    Mutant("fault-ignores-action", "rules.py",
           "input_fault(ops, gap_m, v_host_mps, v_lead_mps, action)",
           "input_fault(ops, gap_m, v_host_mps, v_lead_mps)",
           "a NaN or inf action is not a fault"),
    Mutant("nan-passed-through", "rules.py",
           "brake = ops.where(fault, ops.const(ONE), brake)",
           "brake = brake",
           "a cage passes NaN/inf through instead of failing safe with 1", fast=True),
    # ---------------------------------------------------------------- metrics (rules.py)
    Mutant("closing-sign-flipped", "rules.py",
           "closing = ops.sub(v_host_mps, v_lead_mps)",
           "closing = ops.sub(v_lead_mps, v_host_mps)",
           "closing speed v_lead - v_host", fast=True),
    Mutant("ttc-opening-branch-removed", "rules.py",
           "ttc_inf = ops.and_(not_contact, ops.not_(approaching))",
           "ttc_inf = ops.and_(contact, not_contact)",
           "an opening gap no longer gives TTC = +inf"),
    Mutant("contact-at-zero-missed", "rules.py",
           "contact = ops.le(gap_m, zero)",
           "contact = ops.lt(gap_m, zero)",
           "gap exactly 0 is not contact"),
    Mutant("host-at-rest-divides", "rules.py",
           "moving = ops.lt(zero, v_host_mps)",
           "moving = ops.le(zero, v_host_mps)",
           "v_host = 0 counts as moving: TH divides by zero"),
    Mutant("infinite-metric-ignored", "rules.py",
           "return ops.where(metric.infinite, ops.const(cage.above), brake)",
           "return brake",
           "a +inf metric is not given the `above` value"),
    # ---------------------------------------------------------------- segments (rules.py)
    Mutant("le-to-lt-at-breakpoint", "rules.py",
           "inside = ops.le(m, bound) if closed_right else ops.lt(m, bound)",
           "inside = ops.lt(m, bound) if closed_right else ops.lt(m, bound)",
           "segments closed on the left instead of the right (<= became <)", fast=True),
    Mutant("wrong-segment-at-bound", "rules.py",
           "closed_right: bool = True) -> V:",
           "closed_right: bool = False) -> V:",
           "the runtime uses the right-hand limit at every breakpoint"),
    Mutant("segments-scanned-forward", "rules.py",
           "for seg in reversed(cage.segments):",
           "for seg in cage.segments:",
           "the last segment whose bound is not below the metric wins"),
    Mutant("slope-perturbed", "rules.py",
           "piece = ops.add(ops.mul(ops.const(seg.slope), m), ops.const(seg.intercept))",
           "piece = ops.add(ops.mul(ops.const(seg.slope * Fraction(101, 100)), m), ops.const(seg.intercept))",
           "every slope 1% steeper"),
    Mutant("intercept-perturbed", "rules.py",
           "ops.const(seg.intercept))",
           "ops.const(seg.intercept + Fraction(1, 1000)))",
           "intercepts of sloped segments off by 0.001"),
    # ---------------------------------------------------------------- backends (ops.py)
    Mutant("numpy-le-is-lt", "ops.py",
           "return np.less_equal(a, b)",
           "return np.less(a, b)",
           "numpy backend only: <= computed as <"),
    Mutant("torch-lt-is-le", "ops.py",
           "return self._t.lt(a, b)",
           "return self._t.le(a, b)",
           "torch backend only: < computed as <="),
    Mutant("numpy-isfinite-is-notnan", "ops.py",
           "return np.isfinite(a)",
           "return ~np.isnan(a)",
           "numpy backend only: +-inf is not a fault"),
    Mutant("numpy-constants-float32", "ops.py",
           "return self.dtype(float(x))",
           "return self.dtype(np.float32(float(x)))",
           "numpy backend only: spec constants rounded through float32"),
    Mutant("exact-minimum-is-maximum", "ops.py",
           "def minimum(self, a: Any, b: Any) -> Any:\n        return a if a <= b else b",
           "def minimum(self, a: Any, b: Any) -> Any:\n        return a if a >= b else b",
           "exact backend only: minimum returns the maximum"),
    Mutant("z3-maximum-is-minimum", "ops.py",
           "return self._z3.If(a >= b, a, b)",
           "return self._z3.If(a <= b, a, b)",
           "unsound encoding: the prover's maximum is a minimum"),
    Mutant("z3-lt-is-le", "ops.py",
           "def lt(self, a: Any, b: Any) -> Any:\n        return a < b",
           "def lt(self, a: Any, b: Any) -> Any:\n        return a <= b",
           "unsound encoding: the prover reads < as <="),
)


@dataclass(frozen=True)
class Outcome:
    name: str
    verdict: str  # killed | survived | broken | timeout | harness
    seconds: float
    detail: str  # the killing test, or why broken


def check_targets(mutants: list[Mutant]) -> list[str]:
    """Every mutant's target text must occur exactly once in the working tree's source."""
    problems = []
    for m in mutants:
        text = (ROOT / PACKAGE / m.file).read_text(encoding="utf-8")
        n = text.count(m.old)
        if n != 1:
            problems.append(f"{m.name}: target found {n} times in {PACKAGE}/{m.file} "
                            f"(need exactly 1): {m.old!r}")
    return problems


def make_copy(into: Path, mutant: Mutant | None) -> Path:
    """cageverify/ and property_tests/ copied under ``into``, ``mutant`` applied to the copy."""
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", ".hypothesis")
    shutil.copytree(ROOT / PACKAGE, into / PACKAGE, ignore=ignore)
    shutil.copytree(ROOT / SUITES, into / SUITES, ignore=ignore)
    (into / "pytest.ini").write_text(
        "[pytest]\naddopts = -p no:cacheprovider --strict-markers\n"
        "markers =\n    slow: takes more than a few seconds\n", encoding="utf-8")
    if mutant is not None:
        target = into / PACKAGE / mutant.file
        text = target.read_text(encoding="utf-8")
        if text.count(mutant.old) != 1:  # checked up front too; the copy must match
            raise RuntimeError(f"{mutant.name}: target not found exactly once in the copy")
        target.write_text(text.replace(mutant.old, mutant.new), encoding="utf-8")
    return into


def _env(root: Path) -> dict[str, str]:
    env = dict(os.environ)
    env.update({
        "PYTHONPATH": str(root),
        "HYPOTHESIS_PROFILE": PROFILE,
        "CAGEVERIFY_EXPECT_PACKAGE_DIR": str(root / PACKAGE),
        "PYTHONDONTWRITEBYTECODE": "1",
        "PYTHONHASHSEED": "0",
        "CAGEVERIFY_CACHE": str(root / "kernel-cache"),  # mutants' compiled kernels stay in the copy
    })
    return env


def _junit(path: Path) -> tuple[list[str], list[str]]:
    """(failed test ids, errored test ids) from a JUnit XML report."""
    if not path.exists():
        return [], []
    failed, errored = [], []
    for case in ET.parse(path).getroot().iter("testcase"):
        tid = f"{case.get('classname', '')}::{case.get('name', '')}"
        if case.find("failure") is not None:
            failed.append(tid)
        if case.find("error") is not None:
            errored.append(tid)
    return failed, errored


def run_suites(root: Path, *, stop_first: bool, deselect: list[str], ignore: list[str],
               timeout_s: float) -> tuple[int | None, list[str], list[str], str, float]:
    """pytest on the copy: (exit code or None on timeout, failed, errored, output tail, seconds)."""
    report = root / "junit.xml"
    cmd = [sys.executable, "-m", "pytest", SUITES, "-q", "-p", "no:cacheprovider",
           "--rootdir", str(root), "-c", str(root / "pytest.ini"), f"--junitxml={report}"]
    if stop_first:
        cmd.append("-x")
    for d in deselect:
        cmd += ["--deselect", d]
    for i in ignore:
        cmd += ["--ignore", i]
    start = time.perf_counter()
    try:
        proc = subprocess.run(cmd, cwd=root, env=_env(root), capture_output=True, text=True,
                              timeout=timeout_s, check=False)
    except subprocess.TimeoutExpired:
        return None, [], [], "", time.perf_counter() - start
    failed, errored = _junit(report)
    tail = (proc.stdout + proc.stderr)[-2000:]
    return proc.returncode, failed, errored, tail, time.perf_counter() - start


def _node_id(junit_id: str) -> str:
    """'property_tests.test_05_prover::test_x' -> 'property_tests/test_05_prover.py::test_x'."""
    cls, _, name = junit_id.partition("::")
    return cls.replace(".", "/") + ".py::" + name


def run_mutant(m: Mutant, deselect: list[str], ignore: list[str], timeout_s: float) -> Outcome:
    with tempfile.TemporaryDirectory(prefix=f"mutant-{m.name}-") as tmp:
        root = make_copy(Path(tmp), m)
        rc, failed, errored, tail, secs = run_suites(root, stop_first=True, deselect=deselect,
                                                     ignore=ignore, timeout_s=timeout_s)
    if rc is None:
        return Outcome(m.name, "timeout", secs, f"no result after {timeout_s:.0f} s")
    if rc == 4 and "CAGEVERIFY_EXPECT_PACKAGE_DIR" in tail:
        return Outcome(m.name, "harness", secs, tail.strip().splitlines()[-1])
    if rc == 1 and failed:
        return Outcome(m.name, "killed", secs, failed[0])
    if rc == 0:
        return Outcome(m.name, "survived", secs, "")
    why = {1: "only setup errors", 2: "collection/import error or interrupted", 3: "pytest internal error",
           5: "no tests collected"}.get(rc, f"pytest exit {rc}")
    last = tail.strip().splitlines()[-1] if tail.strip() else ""
    return Outcome(m.name, "broken", secs, f"{why}: {last}"[:200] + (f" ({errored[0]})" if errored else ""))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fast", action="store_true", help="only the CI subset (~5 mutants)")
    ap.add_argument("--jobs", type=int, default=2, help="mutants run in parallel (default 2)")
    ap.add_argument("--only", nargs="+", metavar="NAME", help="run just these mutants")
    ap.add_argument("--list", action="store_true", help="print the catalogue and exit")
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds per pytest run")
    ap.add_argument("--ignore", action="append", default=[], metavar="PATH",
                    help="leave a test file out (e.g. property_tests/test_01_known_answers.py, "
                         "to score the hypothesis properties alone); repeatable")
    ap.add_argument("--deselect", action="append", default=[], metavar="NODEID",
                    help="leave one test out of the mutant runs (pytest node id); repeatable")
    args = ap.parse_args(argv)
    if args.jobs < 1:
        ap.error("--jobs must be at least 1")
    args.ignore = [*NOT_ABOUT_THE_RULES, *args.ignore]

    mutants = [m for m in CATALOGUE if m.fast] if args.fast else list(CATALOGUE)
    if args.only:
        names = {m.name for m in CATALOGUE}
        unknown = sorted(set(args.only) - names)
        if unknown:
            print(f"unknown mutant(s): {', '.join(unknown)}", file=sys.stderr)
            return 2
        mutants = [m for m in CATALOGUE if m.name in set(args.only)]
    if args.list:
        for m in CATALOGUE:
            print(f"{m.name:28s} {m.file:9s} {'fast ' if m.fast else '     '}{m.what}")
        return 0
    problems = check_targets(list(CATALOGUE))
    if problems:
        print("\n".join(problems), file=sys.stderr)
        return 2

    wall = time.perf_counter()
    print(f"baseline: the unmutated copy, profile {PROFILE!r} ...", flush=True)
    with tempfile.TemporaryDirectory(prefix="mutant-baseline-") as tmp:
        root = make_copy(Path(tmp), None)
        rc, failed, errored, tail, secs = run_suites(root, stop_first=False, deselect=[],
                                                     ignore=args.ignore, timeout_s=args.timeout)
    if rc not in (0, 1) or errored or (rc == 1 and not failed):
        print(f"harness error: the unmutated suites did not run cleanly (exit {rc}):\n{tail}",
              file=sys.stderr)
        return 3
    known = [_node_id(t) for t in failed]
    deselect = known + args.deselect
    print(f"baseline: exit {rc} in {secs:.1f} s" + ("" if not known else
          f"; {len(known)} test(s) fail on the unmutated code and are deselected:"))
    for t in known:
        print(f"  known failure  {t}")

    print(f"{len(mutants)} mutant(s), {args.jobs} job(s)"
          + (f", ignoring {', '.join(args.ignore + args.deselect)}" if args.ignore or args.deselect
             else "") + "\n", flush=True)
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        futures = [pool.submit(run_mutant, m, deselect, args.ignore, args.timeout) for m in mutants]
        outcomes = []
        for m, f in zip(mutants, futures, strict=True):
            o = f.result()
            outcomes.append(o)
            print(f"{o.verdict.upper():9s} {m.name:28s} {o.seconds:6.1f} s  {m.what}"
                  + (f"\n          by {o.detail}" if o.detail else ""), flush=True)

    if any(o.verdict == "harness" for o in outcomes):
        print("harness error: a run imported the wrong cageverify", file=sys.stderr)
        return 3
    killed = sum(o.verdict in ("killed", "timeout") for o in outcomes)
    survived = sum(o.verdict == "survived" for o in outcomes)
    broken = sum(o.verdict == "broken" for o in outcomes)
    scored = killed + survived
    score = killed / scored if scored else 0.0
    print(f"\nmutation score: {killed}/{scored} killed ({100 * score:.0f}%)"
          + (f", {broken} broken (not scored)" if broken else "")
          + f"; wall {time.perf_counter() - wall:.0f} s")
    return 0 if killed == len(outcomes) else 1


if __name__ == "__main__":
    sys.exit(main())
