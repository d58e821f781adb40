"""`cageverify simulate`, `audit` and `replay`: the closed loop in the simulator, and its traces."""

import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from cageverify.cli.common import (
    EXIT_INCONCLUSIVE,
    EvidenceOpt,
    SpecOpt,
    ensure_output_dir,
    exit_bad_input,
    exit_code,
    note,
    print_stderr_line,
    progress_bar,
    stdout_console,
    write_evidence,
)
from cageverify.errors import InputError

if TYPE_CHECKING:
    from collections.abc import Callable

    from cageverify.audit import AuditReport
    from cageverify.sim.policies import Policy


def simulate(
    policy: Annotated[str, typer.Option(help="Driver: idm or random.")] = "idm",
    episodes: Annotated[int, typer.Option(help="Naturalistic episodes, seeds SEED..SEED+N-1.", min=1)] = 1,
    seed: Annotated[int, typer.Option(help="First episode seed.")] = 0,
    scenario: Annotated[list[Path] | None, typer.Option(help="Scenario TOML file(s) instead of naturalistic episodes.")] = None,
    spec: SpecOpt = None,
    no_cage: Annotated[bool, typer.Option("--no-cage", help="Record the cage's demands but do not apply them.")] = False,
    out_dir: Annotated[Path | None, typer.Option("--out", "-o", help="Write one Parquet trace per episode here.")] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print the episode summaries as JSON.")] = False,
) -> None:
    """Drive a policy in the vehicle-following simulator, optionally recording traces."""
    from cageverify import spec as specmod
    from cageverify.sim import scenario as scenmod
    from cageverify.sim.policies import IDMPolicy, RandomPolicy
    from cageverify.sim.rollout import as_json, rollout

    policies: dict[str, Callable[[], Policy]] = {"idm": lambda: IDMPolicy(), "random": lambda: RandomPolicy(seed)}
    if policy not in policies:
        exit_bad_input(InputError(None, "--policy", f"unknown policy {policy!r} (allowed: {', '.join(policies)})"))
    try:
        cages = specmod.resolve(spec)
        scens = [scenmod.load(p) for p in scenario] if scenario else None
    except InputError as e:
        exit_bad_input(e)
    with progress_bar("simulating", quiet=json_out) as progress:
        rows = rollout(policies[policy](), seeds=None if scens else list(range(seed, seed + episodes)),
                       scenarios=scens, spec=cages, cage_enabled=not no_cage, trace_dir=out_dir, progress=progress)
    if json_out:
        print(json.dumps(as_json(rows), indent=2))
    else:
        from rich.markup import escape
        from rich.table import Table

        table = Table(title=f"simulate: {policy}, cage {'off' if no_cage else cages.name}", title_justify="left")
        for col in ("episode", "steps", "return", "collided", "interventions", "trace"):
            table.add_column(col)
        for r in rows:
            table.add_row(escape(str(r.seed if r.scenario is None else r.scenario)), str(r.steps),
                          f"{r.episode_return:.1f}", "[red]yes[/]" if r.collided else "no",
                          str(r.interventions), escape(r.trace or "-"))
        stdout_console().print(table)
    raise typer.Exit(exit_code(not r.collided for r in rows))


def audit(
    traces: Annotated[list[Path], typer.Argument(help="Parquet trace file(s).")],
    spec: Annotated[str | None, typer.Option(help="Cage spec to audit against (default: the one in the trace).")] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print the audit as JSON.")] = False,
    max_reported: Annotated[int, typer.Option(help="Violations listed per check and trace.", min=0)] = 20,
    evidence: EvidenceOpt = None,
    digests: Annotated[Path | None, typer.Option("--digests", metavar="FILE", help="With --evidence: write each "
                                                 "trace's SHA-256 and audit result into FILE (JSON), which the "
                                                 "record cites instead of the traces (for traces not kept in the "
                                                 "repository; the report checks those present against it).")]
    = None,
) -> None:
    """Check traces against the cage invariants, recomputing from the raw state."""
    from cageverify import spec as specmod
    from cageverify.audit import audit as run_audit

    ensure_output_dir(evidence, "--evidence")
    if digests is not None and not evidence:
        exit_bad_input(InputError(digests, "--digests", "only with --evidence (the digest list is what the record "
                                  "cites)"))
    try:
        cages = specmod.resolve(spec) if spec is not None else None
        reports = [run_audit(t, cages, max_reported=max_reported) for t in traces]
    except InputError as e:
        exit_bad_input(e)
    if evidence:
        from cageverify import records

        write_evidence(records.audit, evidence, reports, spec=cages, command=sys.argv, digests=digests)
    if json_out:
        print(json.dumps([r.to_json() for r in reports], indent=2, default=str))
    else:
        for r in reports:
            print_audit(r)
    raise typer.Exit(exit_code(r.clean for r in reports))


def print_audit(r: "AuditReport") -> None:
    """One trace's audit: its verdict, the violations listed, the summary figures."""
    from rich.markup import escape
    from rich.table import Table

    out = stdout_console()
    s = r.summary
    verdict = "[green]clean[/]" if r.clean else f"[bold red]{sum(r.counts.values())} violations[/]"
    out.print(f"{escape(r.path)}: {r.rows} steps, {verdict}")
    if not r.clean:
        table = Table(show_edge=False)
        for col in ("check", "step", "t [s]", "values"):
            table.add_column(col)
        for v in r.violations:
            table.add_row(v.check, str(v.step), f"{v.t_s:.2f}",
                          ", ".join(f"{k}={x:.6g}" for k, x in v.values.items()))
        out.print(table)
        out.print("  counts: " + ", ".join(f"{k} {n}" for k, n in r.counts.items() if n), markup=False)
    out.print(f"  min gap {s['min_gap_m']:.2f} m, mean gap {s['mean_gap_m']:.2f} m, "
              f"max v_rel {s['max_v_rel_mps']:.2f} m/s, min TH {s['min_th_s']:.3f} s, "
              f"mean TH {s['mean_th_s']:.3f} s, min TTC {s['min_ttc_s']:.2f} s, "
              f"collisions {s['collisions']}, interventions {s['interventions']}", markup=False)
    for cage, levels in s["time_in_level"].items():
        out.print(f"  {cage} time in level: " + ", ".join(f"{k} {v:.1%}" for k, v in levels.items()),
                  markup=False)


def replay(
    cases: Annotated[list[Path], typer.Argument(help="Saved case folders (an adversarial campaign's "
                                                "<shard>/cases/<kind>_<episode>/).")],
    policy_check: Annotated[bool, typer.Option("--policy/--no-policy", help="Also replay the real follower.")]
    = True,
    json_out: Annotated[bool, typer.Option("--json", help="Print the reports as JSON.")] = False,
) -> None:
    """Replay saved cases through the simulator: they must reproduce their trace bit for bit."""
    from cageverify.campaign.adversarial import replay_case
    from cageverify.errors import InternalError

    reports = []
    for c in cases:
        try:
            reports.append(replay_case(c, check_policy=policy_check))
        except InputError as e:
            exit_bad_input(e)
        except InternalError as e:
            print_stderr_line(f"error: {c}: does not replay: {e}")
            raise typer.Exit(EXIT_INCONCLUSIVE) from None
    if json_out:
        print(json.dumps([r.to_json() for r in reports], indent=2))
    else:
        for r in reports:
            pol = ("not checked" if not r.policy_checked else
                   "reproduces it" if r.policy_matches else f"differs from {r.policy_first_difference} on "
                   f"(collides: {r.policy_collided})")
            note(f"{r.case}: {r.kind}, {r.steps} steps, collided {r.collided}: recorded actions replay "
                 f"exactly; the real follower {pol}")
    raise typer.Exit(exit_code(not r.collided for r in reports))
