"""Build, check and re-check the safety case.

* :func:`check` reads the case and the evidence folder, recomputes every
  record's standing and propagates it through the argument, without rendering.
* :func:`build` does the same and writes the PDF (atomically).
* :func:`recheck` re-runs each record's recheck command and says which no
  longer hold.

*Failures*: by default the items the evidence contradicts or no longer
matches (a solution failed or stale) and every record file that cannot be read;
with ``strict`` also every goal, strategy and solution that is not supported,
whatever the reason (missing, inconclusive, undeveloped included), every record
a wall-clock guard cut short (``reproducible`` false), and every provenance
problem (:func:`provenance`: evidence from a dirty tree, or from more than one
commit). A missing or corrupt record is never a crash: it shows as missing,
with the command that regenerates it; anything else that goes wrong while the
PDF is made is a :class:`ReportError` (an internal error, exit 3), never a
traceback.

*Issue date*: the case is issued on the date of the commit all its evidence
comes from (each record names its commit and that commit's date). Evidence from
several commits or from a dirty tree gives no issue date, and says why.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import logging
import os
import shlex
import signal
import subprocess
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from cageverify import evidence as ev
from cageverify.errors import CageverifyError, InputError
from cageverify.io import atomic_write_bytes, die_with_parent
from cageverify.report import gsn, render
from cageverify.report.gsn import Assessment, Case, ElementType, NodeState, NodeStatus
from cageverify.report.provenance import Provenance, provenance

log = logging.getLogger(__name__)

#: exit codes of the cageverify CLI, by verdict
EXIT_CODE = {ev.Verdict.PASS: 0, ev.Verdict.FAIL: 1, ev.Verdict.INCONCLUSIVE: 3}

#: runs an argv in a folder, returns its exit code
Runner = Callable[[Sequence[str], Path], int]


class ReportError(CageverifyError):
    """The PDF could not be made from inputs that were read without error: a bug of
    cageverify (the CLI's exit code 3), never the user's fault."""


def regenerate_command(case: Case, rid: str, record: ev.Evidence | None) -> str:
    """The command that (re)makes a record: the catalogue's, else the record's own."""
    spec = case.catalogue.get(rid)
    if spec is not None and spec.produce:
        return spec.produce
    if record is not None and (record.recheck or record.run.command):
        return shlex.join(record.recheck or record.run.command)
    return ""


@dataclass(frozen=True)
class CheckResult:
    """The case weighed against the evidence."""

    assessment: Assessment
    digest: str
    failures: tuple[str, ...]
    strict: bool
    provenance: Provenance = field(default_factory=Provenance)
    corrupt: Mapping[str, str] = field(default_factory=dict)  # record id -> why its file cannot be read

    @property
    def ok(self) -> bool:
        return not self.failures

    @property
    def root_supported(self) -> bool:
        a = self.assessment
        return a.nodes[a.case.root].supported

    @property
    def statuses(self) -> Mapping[str, NodeStatus]:
        """Each goal, strategy and solution's state."""
        return self.assessment.nodes

    @property
    def evidence(self) -> Mapping[str, ev.Status]:
        """Each record's state (every catalogue id, and every record found)."""
        return self.assessment.evidence

    def regenerate(self, rid: str) -> str:
        """The command that (re)makes record ``rid`` (empty: none known)."""
        return regenerate_command(self.assessment.case, rid, self.assessment.records.get(rid))

    @property
    def unsupported_records(self) -> list[ev.Status]:
        """Every record (catalogued or found) that is not supported, by id."""
        return [st for _, st in sorted(self.evidence.items()) if st.state is not ev.State.SUPPORTED]


@dataclass(frozen=True)
class BuildResult(CheckResult):
    """A check, plus the PDF written."""

    path: Path = Path()
    pages: int = 0
    figures: int = 0


def _rel(path: Path, root: Path) -> str:
    try:
        return path.resolve().relative_to(root.resolve()).as_posix()
    except ValueError:
        return path.name


def digest(case: Case, evidence_dir: str | Path) -> str:
    """SHA-256 over ``"<sha256> case <file name>"`` for the case file, then
    ``"<sha256> evidence <id>"`` for every record file present (by id) and
    ``"absent evidence <id>"`` for every catalogued id without one, one per line."""
    d = Path(evidence_dir)
    lines = [f"{case.sha256} case {case.path.name}"]
    ids = sorted({*case.catalogue, *(p.stem for p in d.glob("*.json"))} if d.is_dir()
                 else set(case.catalogue))
    for rid in ids:
        p = ev.record_path(d, rid)
        lines.append(f"{ev.sha256_file(p)} evidence {rid}" if p.is_file() else f"absent evidence {rid}")
    return hashlib.sha256(("\n".join(lines) + "\n").encode()).hexdigest()


def _failures(a: Assessment, strict: bool, prov: Provenance, corrupt: Mapping[str, str]) -> tuple[str, ...]:
    out = [f"{rid} corrupt: {why}; regenerate with: {regenerate_command(a.case, rid, None) or 'no command known'}"
           for rid, why in sorted(corrupt.items())]
    for ns in a.unsupported():
        el = a.case.elements[ns.id]
        if strict or (el.type is ElementType.SOLUTION and ns.state in (NodeState.FAILED, NodeState.STALE)):
            out.append(f"{ns.id} {ns.state.value}: {ns.reason()}")
    if strict:
        out += [f"{rid} not reproducible: a wall-clock guard cut a verdict short"
                for rid, rec in sorted(a.records.items()) if not rec.reproducible]
        out += [f"provenance: {p}" for p in prov.problems]
    return tuple(out)


def load_records(evidence_dir: str | Path, case: Case | None = None,
                 ) -> tuple[dict[str, ev.Evidence], dict[str, str]]:
    """The records of a folder by id, and for each record file that cannot stand (not a
    record, its id not its file name, or of another kind than ``case``'s catalogue
    declares) why: the report names it instead of stopping. A folder that is not one
    is an EvidenceError."""
    d = Path(evidence_dir)
    if not d.is_dir():
        if d.exists():
            raise ev.EvidenceError(d, None, "not a folder")
        return {}, {}
    records: dict[str, ev.Evidence] = {}
    corrupt: dict[str, str] = {}
    for p in sorted(d.glob("*.json")):
        try:
            rec = ev.load(p)
        except ev.EvidenceError as e:
            corrupt[p.stem] = e.line()
            continue
        if rec.id != p.stem:
            corrupt[p.stem] = f"{p}: id: record id {rec.id!r} does not match its file name"
            continue
        problem = gsn.kind_problem(case, rec.id, rec) if case is not None else None
        if problem is not None:
            corrupt[p.stem] = f"{p}: kind: {problem}"
            continue
        records[rec.id] = rec
    return records, corrupt


def _assess(case_path: str | Path, evidence_dir: str | Path, root: str | Path, strict: bool,
            ) -> tuple[CheckResult, dict[str, ev.Evidence]]:
    case = gsn.load(case_path)
    records, corrupt = load_records(evidence_dir, case)
    a = gsn.assess(case, records, root, hasher=ev.Hasher(), corrupt=corrupt)
    prov = provenance(records)
    return CheckResult(a, digest(case, evidence_dir), _failures(a, strict, prov, corrupt), strict, prov,
                       corrupt), records


def check(case_path: str | Path, evidence_dir: str | Path, root: str | Path, *,
          strict: bool = False) -> CheckResult:
    """Validate the case and weigh it against the evidence, without rendering."""
    return _assess(case_path, evidence_dir, root, strict)[0]


def figures(a: Assessment, root: str | Path) -> list[render.FigureRef]:
    """(evidence id, image, caption) for every PNG artefact of a present record whose file exists."""
    out = []
    root_p = Path(root)
    for rid, rec in sorted(a.records.items()):
        st = a.evidence[rid]
        changed = {ch.path for ch in st.changes if ch.role == "artefact"}
        for art in rec.artefacts:
            p = root_p / art.path
            if art.path.lower().endswith(".png") and p.is_file():
                cap = art.caption or (rec.title or rec.kind.value)
                out.append(render.FigureRef(rid, p, art.path, cap, art.path not in changed))
    return out


def build(case_path: str | Path, evidence_dir: str | Path, out_pdf: str | Path, root: str | Path,
          *, strict: bool = False) -> BuildResult:
    """Check the case and write the PDF to ``out_pdf`` (atomically).

    Bad input (the case file, the evidence folder) is an InputError; a PDF that cannot
    be made from what was read is a :class:`ReportError`; nothing is written then."""
    root_p = Path(root)
    res, _ = _assess(case_path, evidence_dir, root, strict)
    a, dg = res.assessment, res.digest
    d = Path(evidence_dir)
    try:
        shas = {rid: ev.sha256_file(ev.record_path(d, rid)) for rid in a.records}
        regen = {rid: res.regenerate(rid) for rid in a.evidence}
        lists = _listed_counts(a, root_p)
        meta = render.Meta(case_rel=_rel(Path(case_path), root_p), evidence_rel=_rel(d, root_p), digest=dg,
                           provenance=res.provenance, manifest=render.manifest(a, dg, shas, res.provenance),
                           regenerate=regen, listed=lists)
        figs = figures(a, root_p)
        data, pages = render.render(a, meta, figs)
    except Exception as e:  # ReportLab's LayoutError, or a bug: one line, never a traceback
        raise ReportError(f"the PDF could not be made: {type(e).__name__}: {_one_line(str(e))}") from e
    atomic_write_bytes(out_pdf, data)
    log.info("wrote %s: %d pages, digest %s", out_pdf, pages, dg)
    return BuildResult(a, dg, res.failures, strict, res.provenance, res.corrupt, Path(out_pdf), pages, len(figs))


def _listed_counts(a: Assessment, root: Path) -> dict[str, int]:
    """How many files each readable digest list cited by a record names."""
    out: dict[str, int] = {}
    for rec in a.records.values():
        for art in rec.artefacts:
            if art.lists and art.path not in out:
                try:
                    out[art.path] = len(ev.read_digests(root / art.path))
                except ev.EvidenceError:
                    continue
    return out


def _one_line(text: str, limit: int = 300) -> str:
    line = " ".join(text.split())
    return line if len(line) <= limit else f"{line[:limit]}... ({len(line) - limit} more characters)"


# ------------------------------------------------------------------ re-checking


@dataclass(frozen=True)
class RecheckOutcome:
    """Whether a record still holds when its recheck command is run again.

    It holds when the command exits with the code of the recorded verdict, every
    artefact it lists still has its recorded hash afterwards, and (if the command
    rewrote the record) the verdict, each check's verdict, every count (an integer
    figure), the budgets and the reproducibility flag are unchanged. A record a
    wall-clock guard cut short (``reproducible`` false) cannot be re-checked, and a
    re-run cut short does not reproduce it. Differences in other figures (timings,
    say) are ``notes``, not failures.
    """

    id: str
    holds: bool
    returncode: int | None
    reasons: tuple[str, ...] = ()
    notes: tuple[str, ...] = ()


def run_subprocess(argv: Sequence[str], cwd: Path, timeout_s: float | None = 3600.0) -> int:
    """The default runner: a record's command is untrusted, so it runs only if
    :func:`cageverify.evidence.check_recheck` allows it, through :func:`run_limited`
    (then the exit code is -9 on the time limit, which no verdict expects).
    ``cageverify report recheck`` uses its own runner with ``--time-limit``."""
    ev.check_recheck(argv, None, root=cwd)
    rc = run_limited(argv, cwd, 3600.0 if timeout_s is None else timeout_s)
    return -int(signal.SIGKILL) if rc is None else rc


def recheck_argv(argv: Sequence[str]) -> list[str]:
    """The process a (checked) recheck command starts: the cageverify of the running Python,
    ``python -P -m cageverify.cli ARGS`` (``-P``: no module of the folder it runs in
    shadows cageverify's own; no program is looked up on PATH)."""
    return [sys.executable, "-P", "-m", "cageverify.cli", *argv[1:]]


def run_limited(argv: Sequence[str], cwd: Path, time_limit_s: float) -> int | None:
    """Run a checked recheck command in ``cwd``, in a process group of its own, with no
    shell and no input; its exit code, or None when ``time_limit_s`` cut it short. On the
    time limit, an interrupt or any other way out, and after it exits, the whole group is
    killed, so nothing it started outlives the re-check."""
    proc = subprocess.Popen(recheck_argv(argv), cwd=cwd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True,
                            preexec_fn=functools.partial(die_with_parent, os.getpid()))
    try:
        return proc.wait(timeout=time_limit_s)
    except subprocess.TimeoutExpired:
        return None
    finally:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def recheck(evidence_dir: str | Path, root: str | Path, run: Runner = run_subprocess,
            ids: Sequence[str] | None = None) -> list[RecheckOutcome]:
    """Re-run the recheck command of every record (or of ``ids``), in id order."""
    d, root_p = Path(evidence_dir), Path(root)
    records, corrupt = load_records(d)
    if ids is not None:
        unknown = [i for i in ids if i not in records and i not in corrupt]
        if unknown:
            raise InputError(d, None, f"no evidence record {unknown[0]}")
    if run is run_subprocess:  # the default runner: every command checked before any runs
        for rid in sorted(records if ids is None else [i for i in ids if i in records]):
            rec = records[rid]
            if rec.recheck and rec.reproducible:
                ev.check_recheck(rec.recheck, ev.record_path(d, rid), root=root_p, evidence_dir=d)
    out = []
    for rid in sorted({*records, *corrupt} if ids is None else ids):
        if rid in corrupt:
            out.append(RecheckOutcome(rid, False, None, (f"corrupt record: {corrupt[rid]}",)))
            continue
        before = records[rid]
        if not before.recheck:
            out.append(RecheckOutcome(rid, False, None, ("the record has no recheck command",)))
            continue
        if not before.reproducible:
            out.append(RecheckOutcome(rid, False, None, ("the record is not reproducible (a wall-clock guard cut a "
                                                         "verdict short): there is nothing exact to compare",)))
            continue
        rc = run(before.recheck, root_p)
        reasons: list[str] = []
        notes: list[str] = []
        expected = EXIT_CODE[before.verdict]
        if rc != expected:
            reasons.append(f"exit code {rc}, expected {expected} (verdict {before.verdict.value})")
        path = ev.record_path(d, rid)
        try:
            after = ev.load(path) if path.is_file() else before
        except ev.EvidenceError as e:
            out.append(RecheckOutcome(rid, False, rc, (f"the re-run left a corrupt record: {e.line()}",)))
            continue
        if not after.reproducible:
            reasons.append("the re-run was cut short by a wall-clock guard (not reproducible)")
        if dict(after.budgets) != dict(before.budgets):
            reasons.append(f"budgets {_compact(before.budgets)} -> {_compact(after.budgets)}: not the same run")
        if after.verdict is not before.verdict:
            reasons.append(f"verdict {before.verdict.value} -> {after.verdict.value}")
        for c in before.checks:
            a = after.check(c.name)
            if a is None:
                reasons.append(f"check {c.name} no longer reported")
            elif a.verdict is not c.verdict:
                reasons.append(f"check {c.name}: {c.verdict.value} -> {a.verdict.value}")
        for c in after.checks:
            if before.check(c.name) is None:
                reasons.append(f"check {c.name} is new")
        for k in sorted({*before.figures, *after.figures}):
            old, new = before.figures.get(k), after.figures.get(k)
            if old != new or type(old) is not type(new):
                line = f"figure {k}: {old!r} -> {new!r}"
                (reasons if _is_count(old) or _is_count(new) else notes).append(line)
        for ch in ev.status(before, root_p).changes:
            lead = "not reproduced" if ch.role == "artefact" else "input changed since the record"
            reasons.append(f"{lead}: {ch.describe()}")
        out.append(RecheckOutcome(rid, not reasons, rc, tuple(reasons), tuple(notes)))
    return out


def _is_count(value: object) -> bool:
    """An integer figure (a count of cells, steps, collisions...): reproduced exactly or not at all."""
    return isinstance(value, int) and not isinstance(value, bool)


def _compact(value: object) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"))
