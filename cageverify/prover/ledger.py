"""Verdict ledgers: a proof report and its SMT-LIB files written as one set (``proofs/``),
and a committed ledger re-decided from its files, read as untrusted input."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, replace
from pathlib import Path

import z3

from cageverify import __version__
from cageverify.errors import InputError
from cageverify.io import (
    atomic_write_text,
    load_json,
    output_set,
    printable,
    read_text,
    recover_set,
)
from cageverify.prover.engine import (
    DEFAULT_CVC5_RLIMIT,
    DEFAULT_GUARD_S,
    DEFAULT_RLIMIT,
    Budgeted,
    cross_check,
    fresh_solver,
    to_smtlib,
)
from cageverify.prover.obligations import catalogue
from cageverify.prover.proving import ProofReport, smtlib_header
from cageverify.spec import CageSpec

__all__ = ["MAX_LEDGER_BYTES", "MAX_LEDGER_ENTRIES", "MAX_SMT2_BYTES", "MAX_SMT2_DEPTH", "PENDING", "LedgerCheck",
           "ScriptRun", "check_ledger", "recover_ledger", "strip_cross_check", "write_ledger"]


def write_ledger(report: ProofReport, spec: CageSpec, directory: Path) -> Path:
    """The verdict ledger and SMT-LIB files of a spec, as committed in proofs/.

    Timings are left out (they vary from run to run); each obligation carries
    the SHA-256 of its SMT-LIB file so a reviewer can tie verdict to query.

    The ledger is written as a whole or not at all: the new ``ledger.json`` and
    ``smtlib/`` are written into ``DIR/.ledger-pending/`` first, marked complete,
    then moved into place (:func:`recover_ledger` finishes a move a kill cut short,
    and drops a pending ledger that was never completed).
    """
    directory = Path(directory)
    header = smtlib_header(spec)
    entries = []
    by_id = {q.id: q for q in catalogue(spec)}
    with output_set(directory, PENDING) as pending:
        for r in report.results:
            text = to_smtlib(by_id[r.id], header)
            atomic_write_text(pending / "smtlib" / f"{r.id}.smt2", text)
            entry = r.to_json(with_seconds=False)
            entry["smtlib"] = f"smtlib/{r.id}.smt2"
            entry["smtlib_sha256"] = hashlib.sha256(text.encode()).hexdigest()
            entries.append(entry)
        doc = report.to_json(with_seconds=False)
        doc["results"] = entries
        doc["tool"] = {"cageverify": __version__, "z3": z3.get_version_string()}
        atomic_write_text(pending / "ledger.json", json.dumps(doc, indent=2, sort_keys=False) + "\n")
    return directory / "ledger.json"


#: where a ledger is assembled before it replaces the old one
PENDING = ".ledger-pending"


def recover_ledger(directory: Path) -> None:
    """Bring a ledger folder to a whole state after an interrupted :func:`write_ledger`:
    a pending ledger marked complete is moved into place (each step can be redone), one
    not complete is dropped (the old ledger was never touched)."""
    recover_set(directory, PENDING)


def strip_cross_check(report: ProofReport) -> ProofReport:
    return replace(report, results=tuple(replace(r, cross_check=None) for r in report.results))


@dataclass(frozen=True)
class LedgerCheck:
    id: str
    verdict: str
    expected: tuple[str, str]  # the two check-sat answers the verdict implies
    answers: dict[str, tuple[str, str] | str]  # solver -> answers, or why it failed
    problems: tuple[str, ...]
    #: z3's resource units on this file (both check-sats), when z3 ran
    rlimit_count: int | None = None
    #: False when the wall-clock guard cut an answer short
    reproducible: bool = True

    @property
    def ok(self) -> bool:
        return not self.problems


_EXPECTED = {"proved": ("sat", "unsat"), "refuted": ("sat", "sat")}


def check_ledger(directory: Path, *, solvers: tuple[str, ...] = ("z3", "cvc5"),
                 rlimit: int = DEFAULT_RLIMIT, cvc5_rlimit: int = DEFAULT_CVC5_RLIMIT,
                 guard_s: float = DEFAULT_GUARD_S) -> list[LedgerCheck]:
    """Re-decide a committed ledger's SMT-LIB files from their text, independently
    of the encoder: each file's SHA-256 must match the ledger and each solver's
    answers must match the recorded verdict. Each file gets a fresh context and
    a work budget per solver (``rlimit`` z3 units, ``cvc5_rlimit`` cvc5 units);
    ``guard_s`` is only the outer wall-clock guard."""
    directory = Path(directory)
    if not directory.is_dir():
        raise InputError(directory, None, "not a ledger folder (expected a folder with ledger.json)")
    if (directory / PENDING).exists():
        raise InputError(directory / PENDING, None, "an interrupted `cageverify prove --ledger` left a pending "
                                                    "ledger here: rerun it (it completes or drops the pending one)")
    path = directory / "ledger.json"
    doc = load_json(path, max_bytes=MAX_LEDGER_BYTES)
    entries = doc.get("results") if isinstance(doc, dict) else None
    if not isinstance(entries, list):
        raise InputError(path, "results", "not a verdict ledger: expected an object with a results array")
    if len(entries) > MAX_LEDGER_ENTRIES:
        raise InputError(path, "results", f"{len(entries)} entries, more than the {MAX_LEDGER_ENTRIES} accepted")
    out = []
    for i, e in enumerate(entries):
        oid, verdict, rel, digest = _ledger_entry(e, path, f"results[{i}]")
        problems: list[str] = []
        expected = _EXPECTED.get(verdict, ("?", "?"))
        if verdict not in _EXPECTED:
            problems.append(f"verdict {printable(verdict)!r} is not re-checkable")
        try:
            text = read_text(_inside(directory, rel, path, f"results[{i}].smtlib"), max_bytes=MAX_SMT2_BYTES)
        except InputError as err:
            if err.field is not None and err.field.startswith("results["):
                raise
            out.append(LedgerCheck(oid, verdict, expected, {}, (f"cannot read {rel}: {err.problem}",)))
            continue
        if hashlib.sha256(text.encode()).hexdigest() != digest:
            problems.append(f"{rel} does not match its recorded SHA-256")
        if not _smtlib_shape_ok(text):
            out.append(LedgerCheck(oid, verdict, expected, {}, (*problems, f"{rel} is not an SMT-LIB script "
                                   f"cageverify writes (a (set-logic ...), balanced parentheses at most "
                                   f"{MAX_SMT2_DEPTH} deep)")))
            continue
        answers: dict[str, tuple[str, str] | str] = {}
        count: int | None = None
        reproducible = True
        for solver in solvers:
            try:
                if solver == "z3":
                    run = _z3_script(text, rlimit, guard_s)
                    got, count, reproducible = run.answers, run.rlimit_count, run.reproducible
                    if run.why is not None:
                        problems.append(f"z3: {run.why}")
                else:
                    why: list[str] = []
                    got = cross_check(text, oid, cvc5_rlimit, guard_s, explain=why)
                    problems += [f"cvc5: unknown at {w}" for w in why]
            except (RuntimeError, z3.Z3Exception) as err:  # e.g. a file the solver cannot parse
                why_failed = printable(str(err.value if isinstance(err, z3.Z3Exception) else err))[:300]
                answers[solver] = why_failed
                problems.append(f"{solver} failed: {why_failed}")
                continue
            answers[solver] = got
            if got != expected:
                problems.append(f"{solver} answers {got[0]}, {got[1]}; the verdict {verdict} implies "
                                f"{expected[0]}, {expected[1]}")
        out.append(LedgerCheck(oid, verdict, expected, answers, tuple(problems), count, reproducible))
    return out


#: limits on a ledger read back (the bundled one: 14 entries, files of 4 kB, 16 deep)
MAX_LEDGER_BYTES = 16 * 2**20
MAX_LEDGER_ENTRIES = 10_000
MAX_SMT2_BYTES = 4 * 2**20
MAX_SMT2_DEPTH = 1_000


def _ledger_entry(e: object, path: Path, where: str) -> tuple[str, str, str, str]:
    if not isinstance(e, dict):
        raise InputError(path, where, f"expected an object, got {type(e).__name__}")
    vals = []
    for key in ("id", "verdict", "smtlib", "smtlib_sha256"):
        v = e.get(key)
        if not isinstance(v, str) or not v or len(v) > 512:
            raise InputError(path, f"{where}.{key}", "missing, or not a non-empty string")
        vals.append(v)
    return vals[0], vals[1], vals[2], vals[3]


def _inside(directory: Path, rel: str, path: Path, field: str) -> Path:
    """``directory / rel`` if ``rel`` is a relative path that stays inside the ledger folder
    (no absolute path, no ``..``, no link out of it), else an InputError on the field."""
    p = Path(rel)
    if "\0" in rel or p.is_absolute() or ".." in p.parts:
        raise InputError(path, field, f"{printable(rel)!r} is not a path inside the ledger folder")
    full = directory / p
    try:
        full.resolve().relative_to(directory.resolve())
    except ValueError:
        raise InputError(path, field, f"{printable(rel)!r} leads out of the ledger folder") from None
    return full


def _smtlib_shape_ok(text: str) -> bool:
    """A (set-logic ...) and parentheses balanced and at most MAX_SMT2_DEPTH deep (outside
    strings, quoted symbols and comments): what cageverify writes, and what the parsers take safely."""
    if "(set-logic" not in text:
        return False
    depth, quote = 0, ""
    for c in text:
        if quote:
            if c == quote or (quote == ";" and c == "\n"):
                quote = ""
        elif c in "\"|;":  # a string, a quoted symbol, a comment (to the end of its line)
            quote = c
        elif c == "(":
            depth += 1
            if depth > MAX_SMT2_DEPTH:
                return False
        elif c == ")":
            depth -= 1
            if depth < 0:
                return False
    return depth == 0 and quote in ("", ";")


@dataclass(frozen=True)
class ScriptRun:
    """z3 on an SMT-LIB2 script: its answers, the work they took, and why any is unknown."""

    answers: tuple[str, str]
    rlimit_count: int
    reproducible: bool
    why: str | None


def _z3_script(text: str, rlimit: int = DEFAULT_RLIMIT, guard_s: float = DEFAULT_GUARD_S) -> ScriptRun:
    """Run an SMT-LIB2 script through z3's own parser (not our encoder), in a
    fresh context under one work budget for both check-sats."""
    ctx = z3.Context()
    s = fresh_solver(ctx)
    run = Budgeted(s, rlimit, guard_s)
    answers = []
    # split at the check-sat commands: each chunk is parsed and added in turn
    for chunk in text.split("(check-sat)")[:-1]:
        run.arm()  # before the chunk is parsed: a chunk may hold a (push)
        s.from_string(chunk)
        answers.append(str(run.check()))
    if len(answers) != 2:
        raise RuntimeError(f"expected 2 check-sat commands, found {len(answers)}")
    return ScriptRun((answers[0], answers[1]), run.used, run.reproducible, run.why)
