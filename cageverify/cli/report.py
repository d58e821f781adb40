"""`cageverify report ...`, `recheck` and `record`: the safety case on the command line.

Mounted by :mod:`cageverify.cli`::

    app.add_typer(report_app, name="report")
    app.command("recheck")(recheck)
    app.command("record")(record)

* ``report build``: check the case against the evidence and write the PDF;
* ``report check``: the same without rendering;
* ``report recheck``: re-run every record's recheck command, say which no longer hold;
  only cageverify's own evidence-writing commands run (:func:`cageverify.evidence.check_recheck`),
  each in its own process group under ``--time-limit`` (:func:`cageverify.report.builder.run_limited`);
* ``record --id ID --kind KIND [--about ROLE=PATH ...] [--artefact PATH ...] -- CMD ARGS...``:
  run any command and record its outcome by its exit code (0 pass, 1 fail,
  anything else inconclusive), for the suites that have no command of their own
  (property tests, the mutation script, the backend tests).

Exit codes: 0 all good, 1 failures (or a record that no longer holds, or a
recorded command that failed), 2 bad input (an evidence folder that is missing or
holds no records, a record whose recheck command is not one cageverify runs), 3 a
recorded command that was inconclusive, a re-run cut short by the time limit, or
an internal error of cageverify (a PDF that could not be made: one line, never a
traceback).
"""

import json
import math
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Annotated, Any

import typer

from cageverify.cli.common import exit_bad_input, exit_code, exit_internal_error
from cageverify.errors import InputError
from cageverify.io import load_json, printable

report_app = typer.Typer(no_args_is_help=False, add_completion=False, pretty_exceptions_enable=False, rich_markup_mode=None,
                         help="The safety case: weigh the GSN argument against the evidence records, "
                              "build the PDF, re-check the records.")

CaseOpt = Annotated[Path, typer.Option("--case", help="The GSN argument (TOML).")]
EvidenceDirOpt = Annotated[Path, typer.Option("--evidence", help="The folder of evidence records.")]
RootOpt = Annotated[Path, typer.Option("--root", help="The folder record paths are relative to (the checkout).")]
StrictOpt = Annotated[bool, typer.Option("--strict", help="Fail (exit 1) unless every claim is supported.")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print the result as JSON.")]

DEFAULT_CASE = Path("reports/safety_case.toml")
DEFAULT_EVIDENCE = Path("reports/evidence")
DEFAULT_PDF = Path("reports/safety_case.pdf")


#: a record's reason on one line of `report check`: longer ones are cut (--json and the PDF have them in full)
LINE_CHARS = 300


def clip(text: str, limit: int = LINE_CHARS) -> str:
    """``text`` cut to ``limit`` characters, saying how many more there were."""
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text) - limit} more characters)"


def existing_root(root: Path) -> Path:
    """``--root``, if it is a folder (else bad input, exit 2)."""
    if not root.is_dir():
        exit_bad_input(InputError(root, "--root", "not a folder"))
    return root


def evidence_folder(evidence: Path) -> Path:
    """The evidence folder, if it is one and holds a record: a missing, empty or mistyped
    folder is bad input (exit 2), never "0 of 0 records hold"."""
    try:
        if not evidence.is_dir():
            raise InputError(evidence, "--evidence", "not a folder" if os.path.lexists(evidence) else "no such folder")
        if next(iter(evidence.glob("*.json")), None) is None:  # a record that is not a file is a corrupt one
            raise InputError(evidence, "--evidence", "holds no evidence records (*.json)")
    except OSError as e:
        raise InputError(evidence, "--evidence", f"cannot read: {e.strerror or e}") from None
    return evidence


def summarise(res: Any) -> dict[str, Any]:
    """What check and build print: the root claim, every record's state, the failures."""
    from cageverify import evidence as ev

    a = res.assessment
    root_id = a.case.root
    prov = res.provenance
    return {"digest": res.digest, "root": root_id, "root_state": a.nodes[root_id].state.value,
            "root_supported": res.root_supported, "strict": res.strict,
            "issue_date": prov.issue_date, "commit": prov.commit, "commit_date": prov.date,
            "provenance_problems": list(prov.problems),
            "evidence": {rid: st.state.value for rid, st in sorted(res.evidence.items())},
            "not_supported": [{"id": st.id, "state": st.state.value, "reason": st.reason(),
                               "regenerate": res.regenerate(st.id)
                               if st.state in (ev.State.MISSING, ev.State.STALE) else ""}
                              for st in res.unsupported_records],
            "notes": {rid: list(st.notes) for rid, st in sorted(res.evidence.items()) if st.notes},
            "failures": list(res.failures)}


def print_summary(doc: dict[str, Any]) -> None:
    """The summary as `report check` prints it: one record, note or failure a line."""
    counts = Counter(doc["evidence"].values())
    typer.echo(f"digest {doc['digest']}")
    typer.echo(f"issue date: {doc['issue_date'] or 'none'}"
               + (f" (commit {doc['commit'][:12]})" if doc["issue_date"] else ""))
    for p in doc["provenance_problems"]:
        typer.echo(f"  provenance: {printable(clip(p))}")
    typer.echo(f"root claim {doc['root']}: {doc['root_state']}")
    typer.echo("evidence: " + ", ".join(f"{n} {state}" for state, n in sorted(counts.items())))
    for r in doc["not_supported"]:
        typer.echo(f"  {r['id']} {r['state']}: {printable(clip(r['reason']))}")
        if r["regenerate"]:
            typer.echo(f"    regenerate with: {printable(clip(r['regenerate']))}")
    for rid, notes in doc["notes"].items():
        for n in notes:
            typer.echo(f"  {rid} note: {printable(clip(n))}")
    typer.echo(f"failures: {len(doc['failures'])}" + (" (strict)" if doc["strict"] else ""))
    for f in doc["failures"]:
        typer.echo(f"  {printable(clip(f))}")


@report_app.command("check")
def check_case(case: CaseOpt = DEFAULT_CASE, evidence: EvidenceDirOpt = DEFAULT_EVIDENCE, root: RootOpt = Path("."),
               strict: StrictOpt = False, json_out: JsonOpt = False,
               ids: Annotated[list[str] | None, typer.Option("--id", help="Only these records decide the exit "
                                                             "code: 1 unless each is supported (repeatable).")]
               = None) -> None:
    """Validate the argument and weigh it against the evidence, without rendering."""
    from cageverify import evidence as ev
    from cageverify import report

    root = existing_root(root)
    try:
        evidence_folder(evidence)
        res = report.check(case, evidence, root, strict=strict)
        if ids:
            unknown = [i for i in ids if i not in res.evidence]
            if unknown:
                raise InputError(evidence, "--id", f"no evidence record {unknown[0]} (neither in the case's "
                                 "catalogue nor in the folder)")
            res = replace(res, failures=tuple(f"{i} {res.evidence[i].state.value}: {res.evidence[i].reason()}"
                                              for i in ids if res.evidence[i].state is not ev.State.SUPPORTED))
        doc = summarise(res)
    except InputError as e:
        exit_bad_input(e)
    except Exception as e:  # a bug of cageverify: exit 3, one line
        exit_internal_error(e)
    if json_out:
        typer.echo(json.dumps(doc, indent=2))
    else:
        print_summary(doc)
    raise typer.Exit(exit_code([res.ok]))


@report_app.command("build")
def build_case(case: CaseOpt = DEFAULT_CASE, evidence: EvidenceDirOpt = DEFAULT_EVIDENCE, root: RootOpt = Path("."),
               output: Annotated[Path, typer.Option("-o", "--output", help="The PDF to write.")] = DEFAULT_PDF,
               strict: StrictOpt = False, json_out: JsonOpt = False) -> None:
    """Check the case against the evidence and write the safety-case PDF."""
    from cageverify import report

    if output.suffix.lower() != ".pdf":
        exit_bad_input(InputError(output, "--output", "must end in .pdf"))
    root = existing_root(root)
    try:
        evidence_folder(evidence)
        res = report.build(case, evidence, output, root, strict=strict)
        doc = {"pdf": str(res.path), "pages": res.pages, "figures": res.figures, **summarise(res)}
    except InputError as e:
        exit_bad_input(e)
    except OSError as e:
        exit_bad_input(InputError(output, "--output", f"cannot write: {e.strerror or e}"))
    except Exception as e:  # ReportError (ReportLab could not lay it out) or a bug: exit 3, one line
        exit_internal_error(e)
    if json_out:
        typer.echo(json.dumps(doc, indent=2))
    else:
        typer.echo(f"wrote {res.path}: {res.pages} pages, {res.figures} figures")
        print_summary(doc)
    raise typer.Exit(exit_code([res.ok]))


#: how long one record's re-run may take by default [s]; the slowest committed record
#: (the mutation script) takes about 10 minutes
RECHECK_TIME_LIMIT_S = 3600.0


def recheck_records(evidence: Path, root: Path, ids: list[str] | None, time_limit_s: float
             ) -> tuple[list[Any], set[str]]:
    """Check every chosen record's command first (one that cageverify does not run stops
    everything, before anything ran), then re-run them one by one; the outcomes, and the
    ids of the records the time limit cut short."""
    from cageverify import evidence as ev
    from cageverify import report
    from cageverify.report import builder

    d = evidence_folder(evidence)
    recs, corrupt = builder.load_records(d)
    chosen = list(dict.fromkeys(ids)) if ids else sorted({*recs, *corrupt})
    unknown = [i for i in chosen if i not in recs and i not in corrupt]
    if unknown:
        raise InputError(d, None, f"no evidence record {unknown[0]}")
    for rid in chosen:
        rec = recs.get(rid)
        if rec is not None and rec.recheck and rec.reproducible:
            ev.check_recheck(rec.recheck, ev.record_path(d, rid), root=root, evidence_dir=d)
    outcomes: list[Any] = []
    cut: set[str] = set()
    for rid in chosen:
        def run(argv: Sequence[str], cwd: Path, rid: str = rid) -> int:
            # checked again as it is about to run: an earlier re-run may have rewritten the record
            ev.check_recheck(argv, ev.record_path(d, rid), root=root, evidence_dir=d)
            rc = builder.run_limited(argv, cwd, time_limit_s)
            if rc is None:
                cut.add(rid)
                return -int(signal.SIGKILL)
            return rc

        for o in report.recheck(d, root, run=run, ids=[rid]):
            if o.id in cut:
                o = report.RecheckOutcome(o.id, False, None, (f"cut short by the time limit of {time_limit_s:g} s "
                                                              "(the re-run and all it started were killed)",))
            outcomes.append(o)
    return outcomes, cut


@report_app.command("recheck")
def recheck(evidence: EvidenceDirOpt = DEFAULT_EVIDENCE, root: RootOpt = Path("."),
            ids: Annotated[list[str] | None, typer.Option("--id", help="Re-check only this record "
                                                          "(repeatable).")] = None,
            time_limit: Annotated[float, typer.Option("--time-limit", metavar="S", help="Seconds one "
                                                      "record's re-run may take; one cut short is not "
                                                      "re-checked (exit 3).")] = RECHECK_TIME_LIMIT_S,
            json_out: JsonOpt = False) -> None:
    """Re-run every record's recheck command; say which records no longer hold.

    A record may come from someone else, so only cageverify's own commands that write
    evidence run (`cageverify prove|check-ledger|audit|train|envelope|rss|repair|record|
    evaluate naturalistic|adversarial|ncap`, as this Python's `-m cageverify.cli`, no
    shell, every path inside --root; `record` re-runs only the checkout's
    `python -m pytest PATH...` or `python SCRIPT.py`). A record naming anything else is
    "not a cageverify command: refused to run": exit 2 before anything runs. Each re-run
    runs in its own process group, killed whole at --time-limit. Exit 0 every record
    holds, 1 one no longer holds, 3 one was cut short (not re-checked), 2 bad input
    (a missing or empty evidence folder, an unknown --id, a refused command)."""
    root = existing_root(root)
    if not (math.isfinite(time_limit) and 0 < time_limit <= 1e7):
        exit_bad_input(InputError(None, "--time-limit", f"must be a number of seconds in (0, 1e7], got {time_limit}"))
    try:
        outcomes, cut = recheck_records(evidence, root, ids, time_limit)
    except InputError as e:
        exit_bad_input(e)
    except Exception as e:  # a bug of cageverify: exit 3, one line
        exit_internal_error(e)
    if json_out:
        typer.echo(json.dumps([{"id": o.id, "holds": o.holds, "rechecked": o.id not in cut,
                                "returncode": o.returncode, "reasons": list(o.reasons), "notes": list(o.notes)}
                               for o in outcomes], indent=2))
    else:
        for o in outcomes:
            if o.holds:
                typer.echo(f"{o.id}: holds (exit {o.returncode})")
            elif o.id in cut:
                typer.echo(f"{o.id}: NOT RE-CHECKED: {printable('; '.join(o.reasons))}")
            else:
                typer.echo(f"{o.id}: NO LONGER HOLDS: {printable('; '.join(o.reasons))}")
            for n in o.notes:
                typer.echo(f"  note: {printable(n)}")
        bad = sum(not o.holds for o in outcomes)
        typer.echo(f"{len(outcomes) - bad} of {len(outcomes)} records hold"
                   + (f", {len(cut)} not re-checked (time limit {time_limit:g} s)" if cut else ""))
    # a record that no longer holds outweighs one the time limit cut short (not re-checked)
    raise typer.Exit(exit_code([*(o.holds for o in outcomes if o.id not in cut), *("inconclusive" for _ in cut)]))


@report_app.callback(invoke_without_command=True)
def report_main(ctx: typer.Context,
                check: Annotated[bool, typer.Option("--check", help="Validate only, no PDF (= report check).")]
                = False,
                strict: StrictOpt = False,
                output: Annotated[Path, typer.Option("-o", "--output", help="The PDF to write.")] = DEFAULT_PDF,
                ) -> None:
    """`cageverify report [--check] [--strict] [-o PDF]`: build the PDF (default) or only check;
    the subcommands take the other options."""
    if ctx.invoked_subcommand is not None:
        return
    if check:
        check_case(strict=strict)
    build_case(output=output, strict=strict)


# ------------------------------------------------------------------ record


def parse_about(items: list[str], root: Path) -> dict[str, str]:
    from cageverify import records

    out: dict[str, str] = {}
    for item in items:
        role, sep, path = item.partition("=")
        role, path = role.strip(), path.strip()
        if not sep or not role or not path:
            raise InputError(None, "--about", f"{item!r} is not ROLE=PATH")
        if role in out:
            raise InputError(None, "--about", f"role {role!r} given twice")
        records.inside_root(path, root, f"--about {role}")
        out[role] = path
    return out


def resolve_program(argv: list[str]) -> list[str]:
    """``python`` is the interpreter running cageverify (the one the record's versions
    describe); ``cageverify`` the console script beside it."""
    args = list(argv)
    here = Path(sys.executable)
    if args[0] in ("python", "python3"):
        args[0] = sys.executable
    elif args[0] == "cageverify" and (here.parent / "cageverify").exists():
        args[0] = str(here.parent / "cageverify")
    return args


def read_figures(path: Path) -> dict[str, object]:
    if not os.path.lexists(path):
        raise InputError(path, "--figures", "the command did not write it")
    try:
        doc = load_json(path)
    except InputError as e:
        raise InputError(path, "--figures", f"not a readable JSON file ({e.problem})") from None
    if not isinstance(doc, dict):
        raise InputError(path, "--figures", "must hold a JSON object of figures")
    bad = next((k for k, v in doc.items() if not isinstance(v, str | int | float | bool)), None)
    if bad is not None:
        raise InputError(path, f"--figures {bad}", "a figure must be a number, a string or a boolean")
    return dict(doc)


def record(
    ctx: typer.Context,
    record_id: Annotated[str, typer.Option("--id", help="The evidence id (as in the case's catalogue).")],
    kind: Annotated[str, typer.Option("--kind", help="The record's kind, e.g. property_tests, mutation, "
                                      "backend_agreement, tests.")],
    cmd: Annotated[list[str] | None, typer.Argument(help="The command to run, after '--'.", metavar="-- CMD...",
                                                    show_default=False)] = None,
    about: Annotated[list[str] | None, typer.Option("--about", help="ROLE=PATH the result is about "
                                                    "(repeatable).")] = None,
    artefacts: Annotated[list[Path] | None, typer.Option("--artefact", help="A file the command produces "
                                                         "(repeatable).")] = None,
    evidence: EvidenceDirOpt = DEFAULT_EVIDENCE,
    title: Annotated[str, typer.Option(help="A title for the record.")] = "",
    figures: Annotated[Path | None, typer.Option("--figures", help="A JSON object of figures the command "
                                                 "writes; recorded, and the file fingerprinted.")] = None,
) -> None:
    """Run CMD and record its outcome as evidence: exit 0 pass, 1 fail, anything else inconclusive."""
    from cageverify import evidence as ev
    from cageverify import records

    argv = [*(cmd or []), *ctx.args]
    root = Path.cwd()
    try:
        if not argv:
            raise InputError(None, "CMD", "no command given (cageverify record --id ID --kind KIND -- CMD ...)")
        # id and kind are checked before the command runs, not after a long run
        ev.make(id=record_id, kind=kind, command=argv, verdict=ev.Verdict.PASS, root=root, packages=(),
                code=ev.CodeVersion())
        roles = parse_about(about or [], root)
    except InputError as e:
        exit_bad_input(e)
    recorded = ["cageverify", "record", "--id", record_id, "--kind", kind]
    for item in about or []:
        recorded += ["--about", item]
    for a in artefacts or []:
        recorded += ["--artefact", str(a)]
    recorded += ["--evidence", str(evidence)]
    if title:
        recorded += ["--title", title]
    if figures is not None:
        recorded += ["--figures", str(figures)]
    recorded += ["--", *argv]
    t0 = time.perf_counter()
    try:
        rc = subprocess.run(resolve_program(argv), check=False).returncode
    except OSError as e:
        exit_bad_input(InputError(argv[0], None, f"cannot run: {e.strerror or e}"))
    seconds = time.perf_counter() - t0
    verdict = ev.Verdict.from_exit_code(rc)
    try:
        figs: dict[str, object] = {"exit_code": rc, "seconds": round(seconds, 2)}
        arts: list[str | Path] = list(artefacts or [])
        if figures is not None:
            figs.update(read_figures(figures))
            arts.append(figures)
        rec = records.write_record(evidence, id=record_id, kind=ev.Kind(kind), command=recorded, verdict=verdict,
                            title=title or f"{' '.join(argv)}", about=roles, figures=figs, artefacts=arts)
    except InputError as e:
        exit_bad_input(e)
    except OSError as e:
        exit_bad_input(InputError(evidence, "--evidence", f"cannot write the record: {e.strerror or e}"))
    typer.echo(f"wrote {ev.record_path(evidence, rec.id)}: verdict {verdict.value} (exit {rc})", err=True)
    raise typer.Exit(exit_code([verdict]))
