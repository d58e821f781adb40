"""`cageverify prove`, `check-ledger` and `plot`: the obligations of a cage spec."""

import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from cageverify.cli.common import (
    DEFAULT_GUARD_S,
    DEFAULT_RLIMIT,
    EvidenceOpt,
    GuardOpt,
    RlimitOpt,
    SpecArg,
    ensure_output_dir,
    exit_bad_input,
    exit_code,
    resolve_spec,
    stdout_console,
    write_evidence,
)
from cageverify.errors import InputError

if TYPE_CHECKING:
    from cageverify.prover import ProofReport

_VERDICT_STYLE = {"proved": "green", "refuted": "bold red", "unknown": "yellow", "error": "bold magenta"}


def prove(
    spec: SpecArg = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print the results as JSON.")] = False,
    smtlib: Annotated[Path | None, typer.Option(help="Write each query as an SMT-LIB2 file in DIR.",
                                                metavar="DIR")] = None,
    cross_check: Annotated[bool, typer.Option("--cross-check",
                                              help="Re-decide every query with cvc5; fail on disagreement.")] = False,
    ledger: Annotated[Path | None, typer.Option(help="Also write the verdict ledger and SMT-LIB files to DIR "
                                                "(as in proofs/<spec>/).", metavar="DIR")] = None,
    rlimit: RlimitOpt = DEFAULT_RLIMIT,
    timeout: GuardOpt = DEFAULT_GUARD_S,
    evidence: EvidenceOpt = None,
) -> None:
    """Prove or refute the obligations of a cage spec (range, monotone, continuity, arbitration...)."""
    cages = resolve_spec(spec)
    from cageverify import prover

    ensure_output_dir(smtlib, "--smtlib")
    ensure_output_dir(ledger, "--ledger")
    ensure_output_dir(evidence, "--evidence")
    report = prover.prove(cages, rlimit=rlimit, guard_s=timeout, smtlib_dir=smtlib, cross_check_cvc5=cross_check)
    if ledger is not None:
        prover.write_ledger(prover.strip_cross_check(report), cages, ledger)
    if evidence:
        from cageverify import records

        write_evidence(records.prove, evidence, report, cages, ledger_dir=ledger, command=sys.argv,
                       budgets={"z3_rlimit": report.rlimit, "guard_s": timeout}, reproducible=report.reproducible)
    if json_out:
        print(json.dumps(report.to_json(), indent=2))
    else:
        print_proof_table(report, cages.source)
    raise typer.Exit(exit_code(r.verdict for r in report.results))


def print_proof_table(report: "ProofReport", source: str) -> None:
    """The verdicts as a table, the counts, and one line per refuted obligation."""
    from rich.markup import escape
    from rich.table import Table

    from cageverify.prover.engine import format_value

    out = stdout_console()
    table = Table(title=f"cageverify prove: {report.spec_name}  (sha256 {report.spec_sha256[:12]}…)",
                  title_justify="left")
    table.add_column("obligation", no_wrap=True)
    table.add_column("verdict")
    table.add_column("counterexample / reason")
    table.add_column("s", justify="right")
    cross = any(r.cross_check for r in report.results)
    if cross:
        table.add_column("cvc5")
    for r in report.results:
        v = r.verdict.value
        detail = ""
        if r.counterexample:
            detail = ", ".join(f"{k}={format_value(x)}" for k, x in r.counterexample.items())
        if r.reason:
            detail = f"{detail}  ({r.reason})" if detail else r.reason
        row = [escape(r.id), f"[{_VERDICT_STYLE[v]}]{v}[/]", escape(detail), f"{r.seconds:.3f}"]
        if cross:
            row.append(escape(r.cross_check or ""))
        table.add_row(*row)
    out.print(table)
    c = report.counts()
    total = sum(r.seconds for r in report.results)
    out.print(f"{c['proved']} proved, {c['refuted']} refuted, {c['unknown']} unknown, "
              f"{c['error']} internal errors, in {total:.2f} s  ({source})", highlight=False, markup=False)
    for r in report.results:
        if r.verdict.value == "refuted":
            cex = ", ".join(f"{k}={format_value(x)}" for k, x in (r.counterexample or {}).items())
            out.print(f"finding: {r.id} refuted, i.e. NOT ({r.description}); counterexample: {cex}",
                      highlight=False, markup=False)


def check_ledger(
    directory: Annotated[Path, typer.Argument(help="A ledger folder, e.g. proofs/kuutti2021.")],
    json_out: Annotated[bool, typer.Option("--json", help="Print the checks as JSON.")] = False,
    rlimit: RlimitOpt = DEFAULT_RLIMIT,
    cvc5_rlimit: Annotated[int, typer.Option("--cvc5-rlimit", metavar="N", min=1, help="cvc5's work budget "
                                             "per file, in cvc5's resource units.")] = 1_000_000,
    timeout: GuardOpt = DEFAULT_GUARD_S,
    evidence: EvidenceOpt = None,
) -> None:
    """Re-decide a committed ledger's SMT-LIB files with z3 and cvc5, from the files' text."""
    from cageverify import prover

    ensure_output_dir(evidence, "--evidence")
    try:
        checks = prover.check_ledger(directory, rlimit=rlimit, cvc5_rlimit=cvc5_rlimit, guard_s=timeout)
    except InputError as e:
        exit_bad_input(e)
    if evidence:
        from cageverify import records

        write_evidence(records.check_ledger, evidence, checks, directory, command=sys.argv)
    if json_out:
        print(json.dumps([{"id": c.id, "verdict": c.verdict, "ok": c.ok,
                           "answers": {k: list(v) if isinstance(v, tuple) else v for k, v in c.answers.items()},
                           "problems": list(c.problems),
                           "budget": {"rlimit": rlimit, "cvc5_rlimit": cvc5_rlimit},
                           "rlimit_count": c.rlimit_count, "reproducible": c.reproducible}
                          for c in checks], indent=2))
    else:
        from rich.markup import escape
        from rich.table import Table

        table = Table(title=f"ledger {directory}", title_justify="left")
        for col in ("obligation", "verdict", "z3", "cvc5", "check"):
            table.add_column(col)
        for c in checks:
            ans = {k: ", ".join(v) if isinstance(v, tuple) else "failed" for k, v in c.answers.items()}
            table.add_row(escape(c.id), c.verdict, ans.get("z3", ""), ans.get("cvc5", ""),
                          "[green]ok[/]" if c.ok else f"[red]{escape('; '.join(c.problems))}[/]")
        stdout_console().print(table)
    raise typer.Exit(exit_code([c.ok for c in checks] if checks else [False]))  # no file checked: a finding


def plot(
    spec: SpecArg = None,
    output: Annotated[Path, typer.Option("-o", "--output", help="Image file (png, pdf or svg).")] = Path("cages.png"),
    json_out: Annotated[bool, typer.Option("--json", help="Print the jumps marked as JSON.")] = False,
) -> None:
    """Draw each cage's brake curve (the paper's Figure 2), marking the jumps the prover found."""
    if output.suffix.lower() not in {".png", ".pdf", ".svg"}:
        exit_bad_input(InputError(output, None, "output must end in .png, .pdf or .svg"))
    cages = resolve_spec(spec)
    from cageverify.plot import plot_spec

    ensure_output_dir(output.parent, "--output")
    try:
        jumps = plot_spec(cages, output)
    except OSError as e:
        exit_bad_input(InputError(output, "--output", f"cannot write: {e.strerror or e}"))
    if json_out:
        print(json.dumps({"output": str(output), "jumps": [
            {"cage": c, "at": str(p), "left": str(left), "right": str(right)} for c, p, left, right in jumps]}))
    else:
        out = stdout_console()
        for c, p, left, right in jumps:
            out.print(f"{c}: jump at {p}, from {left} (left) to {right} (right)", highlight=False)
        out.print(f"wrote {output}", highlight=False)
