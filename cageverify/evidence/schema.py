"""The data of an evidence record: its kinds, verdicts and states, the dataclasses of a
record, and the limits a record read from disk must keep.
"""

from __future__ import annotations

import math
import numbers
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

from cageverify.errors import InputError

SCHEMA = 1

#: the largest evidence record and digest list read [bytes] (the committed ones are under 1 MiB)
MAX_RECORD_BYTES = 16 * 2**20
MAX_DIGESTS_BYTES = 64 * 2**20

#: packages whose versions every record carries when they are installed
DEFAULT_PACKAGES = ("numpy", "z3-solver", "cvc5", "torch", "numba", "gymnasium", "onnx",
                    "onnxruntime", "pyarrow", "hypothesis", "reportlab")

#: names skipped when a folder is fingerprinted (caches, never content)
SKIP_NAMES = frozenset({"__pycache__", ".git", ".mypy_cache", ".pytest_cache", ".ruff_cache",
                         ".hypothesis", ".DS_Store"})
SKIP_SUFFIXES = (".pyc", ".pyo")

ID_RE = re.compile(r"^EV-[A-Za-z0-9][A-Za-z0-9._-]*$")
SHA_RE = re.compile(r"^[0-9a-f]{64}$")

Figure = str | int | float | bool


class EvidenceError(InputError):
    """An evidence record that cannot be read, or arguments that cannot make one."""


class Kind(Enum):
    """What kind of run produced a record (a closed list: add a member for a new command)."""

    PROVE = "prove"
    CHECK_LEDGER = "check_ledger"
    PROPERTY_TESTS = "property_tests"
    TESTS = "tests"
    MUTATION = "mutation"
    BACKEND_AGREEMENT = "backend_agreement"
    AUDIT = "audit"
    SIMULATE = "simulate"
    TRAIN = "train"
    RESULTS = "results"
    EVALUATE_NATURALISTIC = "evaluate.naturalistic"
    EVALUATE_ADVERSARIAL = "evaluate.adversarial"
    EVALUATE_NCAP = "evaluate.ncap"
    REPLAY = "replay"
    ENVELOPE = "envelope"
    RSS = "rss"
    REPAIR = "repair"
    BENCH = "bench"


class Verdict(Enum):
    """What the run concluded about what it checked."""

    PASS = "pass"
    FAIL = "fail"
    INCONCLUSIVE = "inconclusive"

    @classmethod
    def from_exit_code(cls, code: int) -> Verdict:
        """The cageverify (and pytest) convention: 0 pass, 1 fail, anything else inconclusive."""
        return {0: cls.PASS, 1: cls.FAIL}.get(code, cls.INCONCLUSIVE)


class State(Enum):
    """A record's standing when the report is built (:func:`status`)."""

    SUPPORTED = "supported"        # current, and the verdict is pass
    FAILED = "failed"              # current, and the verdict is fail
    INCONCLUSIVE = "inconclusive"  # current, and the verdict is inconclusive
    STALE = "stale"                # an artefact or an 'about' file changed since the run
    MISSING = "missing"            # no record, or an artefact / 'about' file is gone


@dataclass(frozen=True)
class CodeVersion:
    """The code a run used: a git commit, and whether tracked files differed from it.

    ``dirty`` is None when it could not be determined (objects that cannot be
    read); ``date`` is the commit's committer date (ISO 8601), None when unknown.
    """

    commit: str = "unknown"
    dirty: bool | None = None
    date: str | None = None

    def describe(self) -> str:
        tail = {True: " (dirty)", False: "", None: " (dirty: unknown)"}[self.dirty]
        when = f" of {self.date}" if self.date else ""
        return f"{self.commit}{when}{tail}"


@dataclass(frozen=True)
class Fingerprint:
    """A file or folder, relative to the root, and its SHA-256 (see :func:`sha256_path`)."""

    path: str
    sha256: str
    caption: str = ""  # artefacts only: the caption of a figure in the report
    lists: bool = False  # artefacts only: a digest list (:func:`write_digests`) of files not kept


@dataclass(frozen=True)
class Check:
    """A named sub-result of a run, e.g. one proof obligation, with its own verdict."""

    name: str
    verdict: Verdict
    detail: str = ""  # a counterexample or a reason


@dataclass(frozen=True)
class Table:
    """A table of results to reproduce in the report (e.g. the paper's Table 3)."""

    title: str
    columns: tuple[str, ...]
    rows: tuple[tuple[Figure, ...], ...]


@dataclass(frozen=True)
class Run:
    """What ran: the command, the versions, the code version."""

    command: tuple[str, ...]
    cageverify: str
    python: str
    packages: Mapping[str, str]
    code: CodeVersion


@dataclass(frozen=True)
class Evidence:
    """One evidence record (schema :data:`SCHEMA`)."""

    id: str
    kind: Kind
    verdict: Verdict
    run: Run
    title: str = ""
    figures: Mapping[str, Figure] = field(default_factory=dict)
    checks: tuple[Check, ...] = ()
    tables: tuple[Table, ...] = ()
    artefacts: tuple[Fingerprint, ...] = ()
    about: Mapping[str, Fingerprint] = field(default_factory=dict)
    recheck: tuple[str, ...] = ()
    created: str | None = None
    budgets: Mapping[str, Any] = field(default_factory=dict)  # the work budgets the run used
    reproducible: bool = True  # False: a wall-clock guard cut a verdict short

    def check(self, name: str) -> Check | None:
        return next((c for c in self.checks if c.name == name), None)

    def failure_detail(self, check: str | None = None) -> str:
        """The counterexample or reason behind a fail / inconclusive verdict, if recorded."""
        if check is not None:
            c = self.check(check)
            if c is not None and c.detail:
                return c.detail
            for key in (f"{check}.counterexample", f"{check}.reason"):
                if key in self.figures:
                    return str(self.figures[key])
            return ""
        for key in ("counterexample", "reason"):
            if key in self.figures:
                return str(self.figures[key])
        bad = [c for c in self.checks if c.verdict is not Verdict.PASS]
        return "; ".join(f"{c.name} {c.verdict.value}" + (f": {c.detail}" if c.detail else "")
                         for c in bad)

    def to_json(self) -> dict[str, Any]:
        return {
            "schema": SCHEMA,
            "id": self.id,
            "kind": self.kind.value,
            "title": self.title,
            "verdict": self.verdict.value,
            "figures": dict(self.figures),
            "checks": [{"name": c.name, "verdict": c.verdict.value, "detail": c.detail}
                       for c in self.checks],
            "tables": [{"title": t.title, "columns": list(t.columns), "rows": [list(r) for r in t.rows]}
                       for t in self.tables],
            "artefacts": [_fp_json(a, caption=True) for a in self.artefacts],
            "about": {role: _fp_json(fp) for role, fp in self.about.items()},
            "run": {
                "command": list(self.run.command),
                "versions": {"cageverify": self.run.cageverify, "python": self.run.python,
                             "packages": dict(self.run.packages)},
                "code": {"commit": self.run.code.commit, "dirty": self.run.code.dirty,
                         "date": self.run.code.date},
            },
            "recheck": list(self.recheck),
            "created": self.created,
            "budgets": json_value(self.budgets, "budgets"),
            "reproducible": self.reproducible,
        }


def _fp_json(fp: Fingerprint, caption: bool = False) -> dict[str, Any]:
    out: dict[str, Any] = {"path": fp.path, "sha256": fp.sha256}
    if caption and fp.caption:
        out["caption"] = fp.caption
    if fp.lists:
        out["lists"] = True
    return out


def json_value(value: object, name: str, source: str | None = None) -> Any:
    """A plain JSON value (object, list, string, finite number, boolean, null), copied;
    anything else is an EvidenceError naming ``name``."""
    if value is None or isinstance(value, bool | str):
        return value
    if isinstance(value, numbers.Integral):
        return int(value)
    if isinstance(value, numbers.Real):
        f = float(value)
        if not math.isfinite(f):
            raise EvidenceError(source, name, f"not a finite number: {value}")
        return f
    if isinstance(value, Mapping):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise EvidenceError(source, name, f"keys must be strings, not {type(k).__name__}")
            out[k] = json_value(v, f"{name}.{k}", source)
        return out
    if isinstance(value, list | tuple):
        return [json_value(v, f"{name}[{i}]", source) for i, v in enumerate(value)]
    raise EvidenceError(source, name, f"not a JSON value: {type(value).__name__}")


@dataclass(frozen=True)
class Change:
    """A fingerprinted file whose hash is not the recorded one (``current`` None: absent)."""

    role: str  # "artefact", "listed" (a file of a digest list) or the 'about' role
    path: str
    recorded: str
    current: str | None
    listed_in: str = ""  # role "listed": the digest list naming the file

    def describe(self) -> str:
        if self.role == "listed":
            what = "absent" if self.current is None else f"changed: sha256 {self.recorded[:12]} -> {self.current[:12]}"
            return f"{self.path} (listed in {self.listed_in}) {what}"
        if self.current is None:
            return f"{self.role} {self.path} is absent (recorded sha256 {self.recorded[:12]})"
        return (f"{self.role} {self.path} changed: sha256 {self.recorded[:12]} -> "
                f"{self.current[:12]}")


@dataclass(frozen=True)
class Status:
    """A record's standing, recomputed from the files now under the root."""

    id: str
    state: State
    reasons: tuple[str, ...] = ()
    changes: tuple[Change, ...] = ()
    verdict: Verdict | None = None  # None: no record
    notes: tuple[str, ...] = ()  # what was not checked and why (never shown as a reason)

    @property
    def current(self) -> bool:
        """The record still describes the files (whatever its verdict)."""
        return self.state not in (State.STALE, State.MISSING)

    def reason(self) -> str:
        return "; ".join(self.reasons)
