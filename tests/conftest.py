"""Shared helpers for the cageverify test suite.

Three kinds of helper live here:

* paths and a subprocess runner for the ``cageverify`` command line;
* builders of spec TOML text, so a test can write one flaw into an otherwise
  valid spec;
* an independent *reference* of the paper's semantics in exact rationals
  (PAPER.md, eq. (11)-(13) and the corners fixed in ``cageverify.rules``),
  written from the spec's definition and not from cageverify's code. The
  counterexample checks of the broken-spec tests use it to confirm, by hand,
  that a refutation really violates its property.
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Sequence
from fractions import Fraction
from pathlib import Path

import pytest

from cageverify import spec as specmod
from cageverify.spec import Cage, CageSpec, Metric

TESTS_DIR = Path(__file__).resolve().parent
REPO = TESTS_DIR.parent
SPECS_DIR = TESTS_DIR / "specs"
BROKEN_DIR = SPECS_DIR / "broken"
CLEAN_SPEC = SPECS_DIR / "clean.toml"
BUNDLED_SPEC = REPO / "cageverify" / "specs" / "kuutti2021.toml"

#: the console script installed in the virtualenv that runs these tests
CLI = Path(sys.executable).parent / "cageverify"

#: +inf in counterexamples and reference metrics
INF = None

# ---------------------------------------------------------------- the CLI


def run_cli(*args: str | Path, cwd: Path | None = None, timeout_s: float = 120.0,
            subprocess_: bool = False) -> subprocess.CompletedProcess[str]:
    """Run ``cageverify ARGS...`` and capture its exit code and text output.

    By default in this process, through :func:`cageverify.cli.main` (the console
    script's own entry point), which saves the second of interpreter start and imports
    a subprocess costs: the suite runs hundreds of commands. A command that starts
    worker processes (``--jobs`` above 1), a test that asks with ``subprocess_=True``,
    or ``CAGEVERIFY_TEST_SUBPROCESS=1`` for the whole suite, runs the installed console
    script as a subprocess instead."""
    argv = [str(a) for a in args]
    import threading

    if (subprocess_ or os.environ.get("CAGEVERIFY_TEST_SUBPROCESS") or _starts_workers(argv)
            or threading.current_thread() is not threading.main_thread()):  # cwd, stdout, alarms: per process
        env = dict(os.environ)
        env.pop("COLUMNS", None)  # rich must not get a say in line breaks through the environment
        env["PYTHONWARNINGS"] = "ignore"
        return subprocess.run([str(CLI), *argv], capture_output=True, text=True,
                              cwd=cwd, env=env, timeout=timeout_s, check=False)
    return _run_in_process(argv, cwd, timeout_s)


def _starts_workers(argv: Sequence[str]) -> bool:
    for i, a in enumerate(argv):
        value = a.split("=", 1)[1] if a.startswith("--jobs=") else argv[i + 1] if (
            a in ("--jobs", "-j") and i + 1 < len(argv)) else None
        if value is not None and value.strip() != "1":
            return True
    return False


def _run_in_process(argv: list[str], cwd: Path | None, timeout_s: float) -> subprocess.CompletedProcess[str]:
    import contextlib
    import io
    import logging
    import signal
    import warnings

    from cageverify import cli

    out, err = io.StringIO(), io.StringIO()
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    here, saved_argv = os.getcwd(), sys.argv

    def _hang(signum: int, frame: object) -> None:
        raise TimeoutError(f"cageverify {' '.join(argv)}: no answer within {timeout_s} s")

    old_alarm = signal.signal(signal.SIGALRM, _hang)
    signal.setitimer(signal.ITIMER_REAL, timeout_s)
    code: int = 0
    try:
        if cwd is not None:
            os.chdir(cwd)
        sys.argv = [str(CLI), *argv]
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                cli.main(argv)
            except SystemExit as e:
                code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    except TimeoutError as e:
        raise subprocess.TimeoutExpired([str(CLI), *argv], timeout_s, out.getvalue(), err.getvalue()) from e
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old_alarm)
        sys.argv = saved_argv
        os.chdir(here)
        for h in list(root.handlers):  # `-v` configures logging: leave it as it was
            if h not in handlers:
                root.removeHandler(h)
        root.setLevel(level)
    return subprocess.CompletedProcess([str(CLI), *argv], code, out.getvalue(), err.getvalue())


def stderr_lines(proc: subprocess.CompletedProcess[str]) -> list[str]:
    """The non-empty lines the command wrote to stderr."""
    return [line for line in proc.stderr.splitlines() if line.strip()]


# ---------------------------------------------------------------- spec text

#: the paper's TH cage segments, as TOML inline tables
TH_SEGMENTS = (
    "{ upto = 0.5, slope = 0, intercept = 1 }",
    "{ upto = 1.0, slope = -1, intercept = 1.5 }",
    "{ upto = 1.6, slope = -0.5, intercept = 1 }",
)
#: the paper's TTC cage segments
TTC_SEGMENTS = (
    "{ upto = 1.0, slope = 0, intercept = 1 }",
    "{ upto = 1.5, slope = -1, intercept = 2 }",
    "{ upto = 2.5, slope = -0.5, intercept = 1.25 }",
)


def cage_toml(name: str = '"TH"', metric: str = '"time_headway"', above: str = "0",
              segments: Sequence[str] = TH_SEGMENTS, *, omit: Sequence[str] = (),
              extra: str = "") -> str:
    """One ``[[cage]]`` table; every value is TOML text, ``omit`` drops keys."""
    fields = {"name": name, "metric": metric, "above": above,
              "segments": "[\n  " + ",\n  ".join(segments) + ",\n]" if segments else "[]"}
    lines = ["[[cage]]"] + [f"{k} = {v}" for k, v in fields.items() if k not in omit]
    if extra:
        lines.append(extra)
    return "\n".join(lines) + "\n"


def spec_toml(cages: Sequence[str] | None = None, *, name: str = '"test"',
              omit: Sequence[str] = (), extra_top: str = "") -> str:
    """A whole spec: top keys, then the cages (default: the paper's TH and TTC)."""
    if cages is None:
        cages = [cage_toml(), cage_toml('"TTC"', '"time_to_collision"', "0", TTC_SEGMENTS)]
    top = []
    if "name" not in omit:
        top.append(f"name = {name}")
    if extra_top:
        top.append(extra_top)
    body = "" if "cage" in omit else "\n".join(cages)
    return "\n".join(top) + "\n\n" + body


def segment(upto: str = "2.0", slope: str = "0", intercept: str = "0", *,
            omit: Sequence[str] = (), extra: str = "") -> str:
    """One segment inline table from TOML value text."""
    parts = [f"{k} = {v}" for k, v in (("upto", upto), ("slope", slope), ("intercept", intercept))
             if k not in omit]
    if extra:
        parts.append(extra)
    return "{ " + ", ".join(parts) + " }"


# ------------------------------------------------ the reference semantics

Metric_ = Fraction | None  # a metric value; None is +inf


def ref_brake(cage: Cage, m: Metric_) -> Fraction:
    """The cage's brake at metric ``m`` by the spec's definition: segment i
    covers (upto[i-1], upto[i]], the first (-inf, upto[0]]; past the last bound
    and at +inf the cage brakes ``above``."""
    if m is None:
        return cage.above
    for seg in cage.segments:
        if m <= seg.upto:
            return seg.slope * m + seg.intercept
    return cage.above


def ref_right_limit(cage: Cage, p: Fraction) -> Fraction:
    """lim_{m -> p+} brake(m): the affine piece that covers (p, p + eps)."""
    for seg in cage.segments:
        if p < seg.upto:
            return seg.slope * p + seg.intercept
    return cage.above


def ref_metrics(gap: Fraction, v_host: Fraction, v_lead: Fraction) -> dict[Metric, Metric_]:
    """TH = gap / v_host and TTC = gap / (v_host - v_lead) with the project's
    corners: contact (gap <= 0) gives 0 for both; a host not moving forward
    gives TH = +inf; a gap that is not closing gives TTC = +inf."""
    if gap <= 0:
        return {Metric.TIME_HEADWAY: Fraction(0), Metric.TIME_TO_COLLISION: Fraction(0)}
    closing = v_host - v_lead
    return {
        Metric.TIME_HEADWAY: gap / v_host if v_host > 0 else INF,
        Metric.TIME_TO_COLLISION: gap / closing if closing > 0 else INF,
    }


def ref_cage_brakes(spec: CageSpec, gap: Fraction, v_host: Fraction, v_lead: Fraction
                    ) -> dict[str, Fraction]:
    ms = ref_metrics(gap, v_host, v_lead)
    return {c.name: ref_brake(c, ms[c.metric]) for c in spec.cages}


def ref_demand(spec: CageSpec, gap: Fraction, v_host: Fraction, v_lead: Fraction) -> Fraction:
    """The largest cage demand (eq. (13) without the policy term)."""
    return max(ref_cage_brakes(spec, gap, v_host, v_lead).values())


def frac(x: object) -> Fraction:
    """A Fraction from a counterexample value (Fraction or its JSON text)."""
    if isinstance(x, Fraction):
        return x
    if isinstance(x, str):
        return Fraction(x)
    raise TypeError(f"not an exact number: {x!r}")


def metric_value(x: object) -> Metric_:
    """A metric from a counterexample value: None / "inf" is +inf."""
    return None if x is None or x == "inf" else frac(x)


# ---------------------------------------------------------------- fixtures


@pytest.fixture(scope="session")
def bundled() -> CageSpec:
    """The paper's cages, as bundled."""
    return specmod.resolve(None)


@pytest.fixture(scope="session")
def clean() -> CageSpec:
    """The continuous variant of the paper's cages (tests/specs/clean.toml)."""
    return specmod.load(CLEAN_SPEC)


TOY_DIR = SPECS_DIR / "toy"


@pytest.fixture(scope="session")
def full_brake() -> CageSpec:
    """Toy cage: brakes fully (1.0) for TH <= 10 s (the BMC known answers)."""
    return specmod.load(TOY_DIR / "full_brake_below_10s.toml")


@pytest.fixture(scope="session")
def never_brake() -> CageSpec:
    """Toy cage: never brakes."""
    return specmod.load(TOY_DIR / "never_brake.toml")


@pytest.fixture(scope="session")
def always_brake() -> CageSpec:
    """Toy cage: brakes fully everywhere, at rest too."""
    return specmod.load(TOY_DIR / "always_brake.toml")


def write_spec(directory: Path, text: str | bytes, name: str = "spec.toml") -> Path:
    """Write spec text (or raw bytes) to a file and return its path."""
    path = directory / name
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text, encoding="utf-8")
    return path
