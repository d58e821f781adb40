"""The `cageverify` command line: parse, call the library, render.

Exit codes: 0 all good, 1 a violation or refutation found, 2 bad input or
usage, 3 inconclusive (an unknown verdict, or an internal error of cageverify).
"""

from __future__ import annotations

import json
import logging
import sys
from collections.abc import Callable
from fractions import Fraction
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, NoReturn, TypeVar

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from cageverify.errors import InputError
from cageverify.io import load_json, parse_fraction, printable

if TYPE_CHECKING:
    from cageverify.campaign.policies import PolicyRef

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Formal verification and analysis of rule-based virtual safety cages.")
out = Console()
err = Console(stderr=True)

SpecArg = Annotated[str | None, typer.Argument(
    help="Cage spec: a TOML file or a bundled name. Default: the paper's cages (kuutti2021).",
    show_default=False)]

_VERDICT_STYLE = {"proved": "green", "refuted": "bold red", "unknown": "yellow", "error": "bold magenta"}


def _printable(text: str) -> str:
    """One line, whatever the input held: control characters are shown escaped."""
    return printable(text)


def _fail(e: InputError) -> NoReturn:
    err.print(f"error: {_printable(e.line())}", highlight=False, soft_wrap=True, markup=False, emoji=False)
    raise typer.Exit(2)


def _writable_dir(path: Path | None, option: str) -> None:
    """Fail with exit 2 unless ``path`` is (or can be made) a folder."""
    if path is None:
        return
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        _fail(InputError(path, option, f"cannot use as an output folder: {e.strerror or e}"))



def _finite(value: float | None) -> float | None:
    """A float option's callback: NaN is refused (a range check alone lets it through)."""
    import math

    if value is not None and not math.isfinite(value):
        raise typer.BadParameter(f"{value} is not a finite number")
    return value


EvidenceOpt = Annotated[Path | None, typer.Option("--evidence", metavar="DIR", help="Also write this run's "
                                                  "evidence record (JSON) into DIR, for `cageverify report`.")]


def _evidence(fn: Callable[..., Any], *args: Any, **kw: Any) -> Any:
    """Write an evidence record (cageverify.records); a path it cannot fingerprint is bad input."""
    try:
        return fn(*args, **kw)
    except InputError as e:
        _fail(e)


@app.callback()
def _main(verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Log progress to stderr.")] = False) -> None:
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)


#: z3's work budget decides verdicts (cageverify.prover.engine); --timeout is only the outer guard
RlimitOpt = Annotated[int, typer.Option("--rlimit", metavar="N", min=1, help="z3's work budget per query, in "
                                        "resource units: an unknown it gives is the same on any machine.")]
GuardOpt = Annotated[float, typer.Option("--timeout", metavar="S", min=0.1, max=1e6, callback=_finite,
                                         help="Outer wall-clock guard per query, in seconds; an answer it cuts short is unknown and marked "
                                         "not reproducible.")]
_RLIMIT, _GUARD_S = 32_000_000, 600.0  # = prover.engine.DEFAULT_RLIMIT, DEFAULT_GUARD_S (z3 loads lazily)


@app.command()
def prove(
    spec: SpecArg = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print the results as JSON.")] = False,
    smtlib: Annotated[Path | None, typer.Option(help="Write each query as an SMT-LIB2 file in DIR.",
                                                metavar="DIR")] = None,
    cross_check: Annotated[bool, typer.Option("--cross-check",
                                              help="Re-decide every query with cvc5; fail on disagreement.")] = False,
    ledger: Annotated[Path | None, typer.Option(help="Also write the verdict ledger and SMT-LIB files to DIR "
                                                "(as in proofs/<spec>/).", metavar="DIR")] = None,
    rlimit: RlimitOpt = _RLIMIT,
    timeout: GuardOpt = _GUARD_S,
    evidence: EvidenceOpt = None,
) -> None:
    """Prove or refute the obligations of a cage spec (range, monotone, continuity, arbitration...)."""
    from cageverify import prover
    from cageverify import spec as specmod

    try:
        cages = specmod.resolve(spec)
    except InputError as e:
        _fail(e)
    _writable_dir(smtlib, "--smtlib")
    _writable_dir(ledger, "--ledger")
    _writable_dir(evidence, "--evidence")
    report = prover.prove(cages, rlimit=rlimit, guard_s=timeout, smtlib_dir=smtlib, cross_check_cvc5=cross_check)
    if ledger is not None:
        prover.write_ledger(prover.strip_cross_check(report), cages, ledger)
    if evidence:
        from cageverify import records

        _evidence(records.prove, evidence, report, cages, ledger_dir=ledger, command=sys.argv,
                  budgets={"z3_rlimit": report.rlimit, "guard_s": timeout}, reproducible=report.reproducible)
    if json_out:
        print(json.dumps(report.to_json(), indent=2))
    else:
        _render_proof(report, cages.source)
    raise typer.Exit(report.exit_code)


def _render_proof(report: object, source: str) -> None:
    from cageverify.prover import ProofReport
    from cageverify.prover.engine import format_value

    assert isinstance(report, ProofReport)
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


@app.command()
def plot(
    spec: SpecArg = None,
    output: Annotated[Path, typer.Option("-o", "--output", help="Image file (png, pdf or svg).")] = Path("cages.png"),
    json_out: Annotated[bool, typer.Option("--json", help="Print the jumps marked as JSON.")] = False,
) -> None:
    """Draw each cage's brake curve (the paper's Figure 2), marking the jumps the prover found."""
    from cageverify import spec as specmod
    from cageverify.plot import plot_spec

    if output.suffix.lower() not in {".png", ".pdf", ".svg"}:
        _fail(InputError(output, None, "output must end in .png, .pdf or .svg"))
    try:
        cages = specmod.resolve(spec)
    except InputError as e:
        _fail(e)
    _writable_dir(output.parent, "--output")
    try:
        jumps = plot_spec(cages, output)
    except OSError as e:
        _fail(InputError(output, "--output", f"cannot write: {e.strerror or e}"))
    if json_out:
        print(json.dumps({"output": str(output), "jumps": [
            {"cage": c, "at": str(p), "left": str(left), "right": str(right)} for c, p, left, right in jumps]}))
    else:
        for c, p, left, right in jumps:
            out.print(f"{c}: jump at {p}, from {left} (left) to {right} (right)", highlight=False)
        out.print(f"wrote {output}", highlight=False)


@app.command()
def simulate(
    policy: Annotated[str, typer.Option(help="Driver: idm or random.")] = "idm",
    episodes: Annotated[int, typer.Option(help="Naturalistic episodes, seeds SEED..SEED+N-1.", min=1)] = 1,
    seed: Annotated[int, typer.Option(help="First episode seed.")] = 0,
    scenario: Annotated[list[Path] | None, typer.Option(help="Scenario TOML file(s) instead of naturalistic episodes.")] = None,
    spec: Annotated[str | None, typer.Option(help="Cage spec (file or bundled name); default kuutti2021.")] = None,
    no_cage: Annotated[bool, typer.Option("--no-cage", help="Record the cage's demands but do not apply them.")] = False,
    out_dir: Annotated[Path | None, typer.Option("--out", "-o", help="Write one Parquet trace per episode here.")] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print the episode summaries as JSON.")] = False,
) -> None:
    """Drive a policy in the vehicle-following simulator, optionally recording traces."""
    from cageverify import spec as specmod
    from cageverify.sim import scenario as scenmod
    from cageverify.sim.policies import IDMPolicy, Policy, RandomPolicy
    from cageverify.sim.rollout import as_json, rollout

    policies: dict[str, Callable[[], Policy]] = {"idm": lambda: IDMPolicy(), "random": lambda: RandomPolicy(seed)}
    if policy not in policies:
        _fail(InputError(None, "--policy", f"unknown policy {policy!r} (allowed: {', '.join(policies)})"))
    try:
        cages = specmod.resolve(spec)
        scens = [scenmod.load(p) for p in scenario] if scenario else None
    except InputError as e:
        _fail(e)
    from rich.progress import Progress

    with Progress(console=err, transient=True, disable=json_out) as prog:
        task = prog.add_task("simulating", total=None)
        rows = rollout(policies[policy](), seeds=None if scens else list(range(seed, seed + episodes)),
                       scenarios=scens, spec=cages, cage_enabled=not no_cage, trace_dir=out_dir,
                       progress=lambda k, n: prog.update(task, completed=k, total=n))
    if json_out:
        print(json.dumps(as_json(rows), indent=2))
    else:
        table = Table(title=f"simulate: {policy}, cage {'off' if no_cage else cages.name}", title_justify="left")
        for col in ("episode", "steps", "return", "collided", "interventions", "trace"):
            table.add_column(col)
        for r in rows:
            table.add_row(escape(str(r.seed if r.scenario is None else r.scenario)), str(r.steps),
                          f"{r.episode_return:.1f}", "[red]yes[/]" if r.collided else "no",
                          str(r.interventions), escape(r.trace or "-"))
        out.print(table)
    raise typer.Exit(1 if any(r.collided for r in rows) else 0)


@app.command()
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

    _writable_dir(evidence, "--evidence")
    if digests is not None and not evidence:
        _fail(InputError(digests, "--digests", "only with --evidence (the digest list is what the record cites)"))
    try:
        cages = specmod.resolve(spec) if spec is not None else None
        reports = [run_audit(t, cages, max_reported=max_reported) for t in traces]
    except InputError as e:
        _fail(e)
    if evidence:
        from cageverify import records

        _evidence(records.audit, evidence, reports, spec=cages, command=sys.argv, digests=digests)
    if json_out:
        print(json.dumps([r.to_json() for r in reports], indent=2, default=str))
    else:
        for r in reports:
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
    raise typer.Exit(0 if all(r.clean for r in reports) else 1)


@app.command()
def train(
    ctx: typer.Context,
    config: Annotated[Path, typer.Argument(help="Training config TOML (training/*.toml).")],
    seed: Annotated[int | None, typer.Option(help="Override the config's seed.")] = None,
    out_dir: Annotated[Path | None, typer.Option("--out", "-o", help="Run folder (default runs/<env>__<name>__<seed>__<time>).")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue from the run folder's last checkpoint.")] = False,
    episodes: Annotated[int | None, typer.Option(help="Override the episode budget.", min=1)] = None,
    episode_steps: Annotated[int | None, typer.Option(help="Override the episode length (steps).", min=1)] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
    evidence: EvidenceOpt = None,
) -> None:
    """Train a DDPG policy with the safety cage as weak supervision (the paper's method)."""
    import time as _time

    from rich.progress import Progress

    from cageverify.train import config as cfgmod
    from cageverify.train.trainer import main as train_main

    try:
        cfg = cfgmod.load(config, seed=seed, episodes=episodes, episode_steps=episode_steps)
        from cageverify import spec as specmod

        specmod.resolve(cfg.spec)
    except InputError as e:
        _fail(e)
    _writable_dir(evidence, "--evidence")
    if out_dir is None:
        if resume:
            _fail(InputError(None, "--out", "--resume needs the run folder to continue"))
        out_dir = Path("runs") / f"VehicleFollowing__{cfg.name}__{cfg.seed}__{int(_time.time())}"
    _hold(ctx, out_dir, "--out")
    with Progress(console=err, transient=True, disable=json_out) as prog:
        task = prog.add_task(f"training {cfg.name}", total=cfg.episodes)
        try:
            result = train_main(cfg, out_dir, resume=resume,
                                progress=lambda k, n: prog.update(task, completed=k, total=n))
        except InputError as e:  # e.g. a checkpoint that is not a weights-only one
            _fail(e)
    doc = {"out": str(result.out_dir), "episodes": result.episodes, "env_steps": result.env_steps,
           "updates": result.updates, "collisions": result.collisions, "wall_s": round(result.wall_s, 2)}
    if evidence:
        from cageverify import records

        _evidence(records.train, evidence, result.out_dir, config, command=sys.argv)
    if json_out:
        print(json.dumps(doc, indent=2))
    else:
        out.print(f"trained {cfg.name} (seed {cfg.seed}): {result.episodes} episodes, {result.env_steps:,} env steps, "
                  f"{result.updates:,} updates, {result.collisions} collisions, {result.wall_s:.1f} s -> "
                  f"{result.out_dir}/policy", highlight=False, markup=False)


@app.command("plot-training")
def plot_training_cmd(
    runs: Annotated[list[Path], typer.Argument(help="Run folders (with metrics.jsonl); seeds of a model are averaged.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Image file (png, pdf or svg).")] = Path("training.png"),
    window: Annotated[int, typer.Option(help="Moving-average window [episodes].", min=1)] = 20,
) -> None:
    """Per-episode training reward, raw and moving average (the paper's Figures 5 and 6)."""
    from cageverify.train.plots import plot_training, read_metrics

    groups: dict[str, list[Path]] = {}
    for r in runs:
        if not r.is_dir():
            _fail(InputError(r, None, "not a training run folder (expected a folder with config.json and "
                                      "metrics.jsonl)"))
        try:
            cfg = load_json(r / "config.json", max_bytes=2**20)
            if not isinstance(cfg, dict):
                raise InputError(r / "config.json", None, f"expected a JSON object, got {type(cfg).__name__}")
            if not read_metrics(r):
                raise InputError(r / "metrics.jsonl", None, "no episodes logged: nothing to plot")
        except InputError as e:
            _fail(e)
        except (OSError, ValueError) as e:
            _fail(InputError(r, None, f"not a training run folder ({e})"))
        groups.setdefault(str(cfg.get("name", r.name)), []).append(r)
    _writable_dir(output.parent, "--output")
    plot_training(groups, output, window=window)
    out.print(f"wrote {output}", highlight=False, markup=False)


@app.command("plot-reward")
def plot_reward_cmd(
    output: Annotated[Path, typer.Option("-o", "--output", help="Image file (png, pdf or svg).")] = Path("reward.png"),
) -> None:
    """Draw the training reward as a function of the headway."""
    from cageverify.train.plots import plot_reward

    _writable_dir(output.parent, "--output")
    plot_reward(output)
    out.print(f"wrote {output}", highlight=False, markup=False)


@app.command()
def results(
    runs_root: Annotated[Path, typer.Argument(help="Folder of runs: <model>/seed<k>/ (e.g. training/runs).")],
    out_dir: Annotated[Path, typer.Option("--out", "-o", help="Where the curves and results.json go.")] = Path("training"),
    test_episodes: Annotated[int, typer.Option(help="Naturalistic test episodes per seed (5 min each).", min=1)] = 24,
) -> None:
    """Training figures and a naturalistic test (cages disabled) of every trained model."""
    from cageverify.train.results import build

    if not runs_root.is_dir():
        _fail(InputError(runs_root, None, "not a folder"))
    _writable_dir(out_dir, "--out")
    try:
        res, table = build(runs_root, out_dir, test_episodes)
    except InputError as e:
        _fail(e)
    if not res:
        _fail(InputError(runs_root, None, "no finished runs (<model>/seed<k>/policy) found"))
    print(table)


@app.command("check-ledger")
def check_ledger(
    directory: Annotated[Path, typer.Argument(help="A ledger folder, e.g. proofs/kuutti2021.")],
    json_out: Annotated[bool, typer.Option("--json", help="Print the checks as JSON.")] = False,
    rlimit: RlimitOpt = _RLIMIT,
    cvc5_rlimit: Annotated[int, typer.Option("--cvc5-rlimit", metavar="N", min=1, help="cvc5's work budget "
                                             "per file, in cvc5's resource units.")] = 1_000_000,
    timeout: GuardOpt = _GUARD_S,
    evidence: EvidenceOpt = None,
) -> None:
    """Re-decide a committed ledger's SMT-LIB files with z3 and cvc5, from the files' text."""
    from cageverify import prover

    _writable_dir(evidence, "--evidence")
    try:
        checks = prover.check_ledger(directory, rlimit=rlimit, cvc5_rlimit=cvc5_rlimit, guard_s=timeout)
    except InputError as e:
        _fail(e)
    if evidence:
        from cageverify import records

        _evidence(records.check_ledger, evidence, checks, directory, command=sys.argv)
    if json_out:
        print(json.dumps([{"id": c.id, "verdict": c.verdict, "ok": c.ok,
                           "answers": {k: list(v) if isinstance(v, tuple) else v for k, v in c.answers.items()},
                           "problems": list(c.problems),
                           "budget": {"rlimit": rlimit, "cvc5_rlimit": cvc5_rlimit},
                           "rlimit_count": c.rlimit_count, "reproducible": c.reproducible}
                          for c in checks], indent=2))
    else:
        table = Table(title=f"ledger {directory}", title_justify="left")
        for col in ("obligation", "verdict", "z3", "cvc5", "check"):
            table.add_column(col)
        for c in checks:
            ans = {k: ", ".join(v) if isinstance(v, tuple) else "failed" for k, v in c.answers.items()}
            table.add_row(escape(c.id), c.verdict, ans.get("z3", ""), ans.get("cvc5", ""),
                          "[green]ok[/]" if c.ok else f"[red]{escape('; '.join(c.problems))}[/]")
        out.print(table)
    raise typer.Exit(0 if checks and all(c.ok for c in checks) else 1)


evaluate_app = typer.Typer(no_args_is_help=True, help="Test campaigns on any policy: naturalistic, adversarial, "
                           "Euro NCAP. Campaigns run in shards (local processes or Ray) and resume.")
app.add_typer(evaluate_app, name="evaluate")

ShippedOpt = Annotated[bool, typer.Option("--shipped", help="Add the IDM, every shipped model "
                                           "(training/runs/*/seed*) and the A2C baseline (training/baselines).")]
PolicyArgs = Annotated[list[str] | None, typer.Argument(
    help="Policies: 'idm', a policy folder (training/runs/ddpg_sc/seed0/policy), or an ONNX card (.toml); "
         "optionally labelled: ddpg_sc=training/runs/ddpg_sc/seed0/policy.", show_default=False)]
BackendOpt = Annotated[str, typer.Option(help="Where shards run: local (processes) or ray.")]
JobsOpt = Annotated[int, typer.Option("--jobs", "-j", help="Parallel shards (local processes, or Ray CPUs "
                                      "of a new local instance).", min=1)]
AddressOpt = Annotated[str | None, typer.Option(help="Ray cluster address (default: start a local instance).")]
FreshOpt = Annotated[bool, typer.Option("--fresh", help="Discard finished shards in OUT and start over.")]


def _policy_refs(refs: list[str], shipped: bool = False) -> list[PolicyRef]:
    from cageverify.campaign import policies as polmod

    if shipped:
        refs = [*polmod.shipped(Path.cwd()), *refs]
    if not refs:
        raise InputError(None, "policy", "no policy given (name one, or use --shipped in a checkout)")
    parsed = [polmod.parse(r) for r in refs]
    labels = [r.label for r in parsed]
    dup = sorted({x for x in labels if labels.count(x) > 1})
    if dup:
        raise InputError(None, "policy", f"two policies share the label {dup[0]!r}; label them: NAME=PATH")
    # each campaign fingerprints (loads) every policy while planning, in this process: a bad one
    # fails there with one line, never inside a worker
    return parsed


T = TypeVar("T")


def _hold(ctx: typer.Context, folder: Path, option: str) -> None:
    """Lock an output folder until the command ends (its context exits the lock, also on an
    exit code or an error): a second cageverify run into it is one line and exit 2, never a race."""
    from cageverify.campaign.shards import locked

    try:
        ctx.with_resource(locked(folder, option))
    except InputError as e:
        _fail(e)


def _campaign(quiet: bool, run: Callable[[Callable[[int, int, str], None]], T]) -> T:
    """Run a campaign with a progress bar over its shards; bad input is one line and exit 2."""
    from rich.progress import Progress

    try:
        with Progress(console=err, transient=True, disable=quiet) as prog:
            task = prog.add_task("shards", total=None)

            def update(done: int, total: int, key: str) -> None:
                prog.update(task, completed=done, total=total, description=f"shards ({key})")

            return run(update)
    except InputError as e:
        _fail(e)


@evaluate_app.command("naturalistic")
def evaluate_naturalistic(
    ctx: typer.Context,
    policy: PolicyArgs = None,
    shipped: ShippedOpt = False,
    out_dir: Annotated[Path, typer.Option("--out", "-o", help="Campaign folder: shards, traces, table.{md,csv,json}.")]
    = Path("campaigns/naturalistic"),
    spec: Annotated[str | None, typer.Option(help="Cage spec (file or bundled name); default kuutti2021.")] = None,
    cage: Annotated[bool, typer.Option("--cage/--no-cage", help="Cages enabled at test (the paper: disabled).")]
    = False,
    episodes: Annotated[int, typer.Option(help="Scenarios of the fixed set to run (all: 120 = 10 h).", min=1)] = 120,
    shard_size: Annotated[int, typer.Option(help="Episodes per shard (batched in one simulator).", min=1)] = 60,
    traces: Annotated[bool, typer.Option("--traces/--no-traces", help="Record and audit every episode's trace.")]
    = True,
    backend: BackendOpt = "local", jobs: JobsOpt = 2, address: AddressOpt = None, fresh: FreshOpt = False,
    json_out: Annotated[bool, typer.Option("--json", help="Print table.json instead of the Markdown table.")] = False,
    evidence: EvidenceOpt = None,
) -> None:
    """The paper's naturalistic test: 120 fixed 5-minute scenarios per policy, Table 3 beside the paper's."""
    from cageverify import spec as specmod
    from cageverify.campaign import naturalistic

    _writable_dir(out_dir, "--out")
    _hold(ctx, out_dir, "--out")
    rows = _campaign(json_out, lambda progress: naturalistic.evaluate(
        _policy_refs(policy or [], shipped), specmod.resolve(spec), out_dir, cage_enabled=cage,
        episodes=episodes, shard_size=shard_size, traces=traces, backend=backend, jobs=jobs, address=address,
        fresh=fresh, progress=progress))
    if evidence:
        from cageverify import records

        _evidence(records.naturalistic, evidence, out_dir, rows, cage_enabled=cage, spec=spec, command=sys.argv)
    if json_out:
        print((out_dir / "table.json").read_text(encoding="utf-8"), end="")
    else:
        print((out_dir / "table.md").read_text(encoding="utf-8"))
        err.print(f"wrote {out_dir}/table.md, table.csv, table.json", highlight=False, markup=False)
    raise typer.Exit(1 if any(r["metrics"]["collisions"] for r in rows) else 0)


@evaluate_app.command("ncap")
def evaluate_ncap(
    ctx: typer.Context,
    policy: PolicyArgs = None,
    shipped: ShippedOpt = False,
    out_dir: Annotated[Path, typer.Option("--out", "-o", help="Campaign folder: shards, ncap.md, ncap.json.")]
    = Path("campaigns/ncap"),
    spec: Annotated[str | None, typer.Option(help="Cage spec (file or bundled name); default kuutti2021.")] = None,
    backend: BackendOpt = "local", jobs: JobsOpt = 2, address: AddressOpt = None, fresh: FreshOpt = False,
    json_out: Annotated[bool, typer.Option("--json", help="Print ncap.json instead of the tables.")] = False,
    evidence: EvidenceOpt = None,
) -> None:
    """Euro NCAP AEB Car-to-Car Rear (CCRs, CCRm, CCRb), every policy, cage off and on."""
    from cageverify import spec as specmod
    from cageverify.campaign import ncap

    _writable_dir(out_dir, "--out")
    _hold(ctx, out_dir, "--out")
    doc = _campaign(json_out, lambda progress: ncap.evaluate(
        _policy_refs(policy or [], shipped), specmod.resolve(spec), out_dir, backend=backend, jobs=jobs,
        address=address, fresh=fresh, progress=progress))
    if evidence:
        from cageverify import records

        _evidence(records.ncap, evidence, out_dir, doc, spec=spec, command=sys.argv)
    print((out_dir / ("ncap.json" if json_out else "ncap.md")).read_text(encoding="utf-8"), end="")
    # exit 1 when the cage-protected vehicle hits the target (the policy alone is reported, not judged)
    hit = any(r["impact"] for p in doc["policies"].values() for r in p.get("cage_on", []))
    raise typer.Exit(1 if hit else 0)


@evaluate_app.command("adversarial")
def evaluate_adversarial(
    ctx: typer.Context,
    policy: PolicyArgs = None,
    out_dir: Annotated[Path, typer.Option("--out", "-o", help="Campaign folder: shards, saved cases, "
                                          "adversarial.{md,json}, figures.")] = Path("campaigns/adversarial"),
    ranges: Annotated[str, typer.Option(help="Lead speed ranges, comma-separated: training = [17, 40] m/s, "
                                        "low = [12, 30] m/s.")] = "training,low",
    adversaries: Annotated[int, typer.Option(help="Adversaries per policy and range (seeds 0..N-1).", min=1)] = 3,
    episodes: Annotated[int, typer.Option(help="Training episodes of each adversary (the paper: 2500).", min=1)]
    = 2500,
    episode_steps: Annotated[int, typer.Option(help="Steps per episode (25 Hz).", min=1)] = 1500,
    cage: Annotated[bool, typer.Option("--cage/--no-cage", help="Cages enabled (the paper: disabled).")] = False,
    spec: Annotated[str, typer.Option(help="Cage spec: a bundled name or a file (used with --cage; recorded).")]
    = "kuutti2021",
    backend: BackendOpt = "local", jobs: JobsOpt = 2, address: AddressOpt = None, fresh: FreshOpt = False,
    json_out: Annotated[bool, typer.Option("--json", help="Print adversarial.json instead of the table.")] = False,
    evidence: EvidenceOpt = None,
) -> None:
    """The paper's adversarial test: A2C adversaries drive the lead (r_A = min(1/TH, 100)) against each policy."""
    from cageverify import spec as specmod
    from cageverify.campaign import adversarial

    _writable_dir(out_dir, "--out")
    _hold(ctx, out_dir, "--out")

    def run(progress: Callable[[int, int, str], None]) -> list[dict[str, Any]]:
        specmod.resolve(spec)
        return adversarial.evaluate(
            _policy_refs(policy or []), out_dir, speed_ranges=[r.strip() for r in ranges.split(",") if r.strip()],
            adversaries=adversaries, episodes=episodes,
            config={"episode_steps": episode_steps, "cage_enabled": cage, "spec": spec},
            backend=backend, jobs=jobs, address=address, fresh=fresh, progress=progress)

    rows = _campaign(json_out, run)
    if evidence:
        from cageverify import records

        _evidence(records.adversarial, evidence, out_dir, rows, command=sys.argv)
    if json_out:
        print((out_dir / "adversarial.json").read_text(encoding="utf-8"), end="")
    else:
        print(adversarial.render_markdown(rows))
        err.print(f"wrote {out_dir}/adversarial.md, adversarial.json and the figures", highlight=False, markup=False)
    raise typer.Exit(1 if any(sum(r["collisions"]) for r in rows) else 0)


@app.command()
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
            _fail(e)
        except InternalError as e:
            err.print(f"error: {c}: does not replay: {_printable(str(e))}", markup=False, highlight=False)
            raise typer.Exit(3) from None
    if json_out:
        print(json.dumps([r.to_json() for r in reports], indent=2))
    else:
        for r in reports:
            pol = ("not checked" if not r.policy_checked else
                   "reproduces it" if r.policy_matches else f"differs from {r.policy_first_difference} on "
                   f"(collides: {r.policy_collided})")
            out.print(f"{r.case}: {r.kind}, {r.steps} steps, collided {r.collided}: recorded actions replay "
                      f"exactly; the real follower {pol}", highlight=False, markup=False)
    raise typer.Exit(1 if any(r.collided for r in reports) else 0)


@app.command("train-a2c")
def train_a2c(
    config: Annotated[Path, typer.Argument(help="A2C follower config (TOML), e.g. training/a2c.toml.")],
    seed: Annotated[int, typer.Option(help="Run seed.")] = 0,
    out_dir: Annotated[Path, typer.Option("--out", "-o", help="Run folder (policy/, metrics.jsonl, config.json).")]
    = Path("runs/a2c"),
) -> None:
    """Train the A2C vehicle follower (the paper's earlier baseline) with the adversary's A2C code."""
    from rich.progress import Progress

    from cageverify.train import a2c

    _writable_dir(out_dir, "--out")
    try:
        cfg = a2c.load_config(config)
        with Progress(console=err, transient=True) as prog:
            task = prog.add_task("training", total=None)
            path = a2c.train_follower(cfg, out_dir, seed=seed,
                                      progress=lambda k, n: prog.update(task, completed=k, total=n))
    except InputError as e:
        _fail(e)
    out.print(f"wrote {path}", highlight=False, markup=False)


def _internal(e: Exception) -> NoReturn:
    """A solver that gave no usable answer, or cageverify contradicting itself: exit 3."""
    err.print(f"error: {_printable(str(e))}", highlight=False, soft_wrap=True, markup=False, emoji=False)
    raise typer.Exit(3)


@app.command()
def envelope(
    spec: SpecArg = None,
    out_dir: Annotated[Path, typer.Option("--out", "-o", help="envelope.json, envelope.png and every "
                                          "counterexample (scenario.toml + actions.npy).")] = Path("envelope"),
    at: Annotated[str | None, typer.Option(help="One query instead of the grid: v=25,th=2,closing=0,mu=0.8,"
                                           "decel=6 (a point; host speed [m/s], headway [s], closing speed "
                                           "[m/s], friction, lead's maximum deceleration [m/s^2]); gap=3 [m] "
                                           "instead of th= for a host at rest (v=0).")] = None,
    horizon: Annotated[float, typer.Option(help="Horizon [s] (at 25 Hz).", min=0.04, max=3600.0,
                                           callback=_finite)] = 10.0,
    z3_rlimit: Annotated[int | None, typer.Option("--z3-rlimit", help="z3 work budget per query, in resource "
                                                  "units (default: 150000 for --at, 15000 per grid cell).",
                                                  min=1)] = None,
    paving_budget: Annotated[int | None, typer.Option("--paving-budget", help="Box-paving work budget per "
                                                      "query, in work units: 1 per box mapped, 64 per pass (default: "
                                                      "100000 for --at, 6000 per grid cell; 0: no paving).",
                                                      min=0)] = None,
    guard: Annotated[float | None, typer.Option("--guard", help="Outer wall-clock guard per query, in seconds (default: "
                                                "none). A verdict it cuts short is unknown and flagged not "
                                                "reproducible.", min=0.01, max=1e6,
                                                callback=_finite)] = None,
    jobs: JobsOpt = 2,
    cache: Annotated[bool, typer.Option("--cache/--no-cache", help="Reuse a cached grid result.")] = True,
    standstill: Annotated[bool, typer.Option("--standstill/--no-standstill", help="After the grid, ask per friction "
                                             "whether a host at rest can be driven into a lead at rest 2-3 m "
                                             "ahead within 30 s.")] = True,
    json_out: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
    evidence: EvidenceOpt = None,
) -> None:
    """Policy-agnostic safety of the caged loop by bounded model checking: proved, refuted (replayed) or unknown."""
    from dataclasses import replace

    from rich.progress import Progress

    from cageverify import spec as specmod
    from cageverify.analysis import bmc as bmcmod
    from cageverify.analysis import envelope as envmod
    from cageverify.prover.engine import ProofVerdict

    _writable_dir(out_dir, "--out")
    steps = max(1, round(horizon * 25))  # the paper's 25 Hz
    try:
        cages = specmod.resolve(spec)
        if at is not None:
            keys = ("v", "gap", "closing", "mu", "decel") if "gap=" in at.replace(" ", "") else \
                ("v", "th", "closing", "mu", "decel")
            vals = _keyvals(at, "--at", keys)
            d = bmcmod.BmcConfig()
            cfg = replace(d, horizon_steps=steps, z3_rlimit=d.z3_rlimit if z3_rlimit is None else z3_rlimit,
                          paving_budget=d.paving_budget if paving_budget is None else paving_budget, guard_s=guard)
            v, cl = vals["v"], vals["closing"]
            gap = vals["gap"] if "gap" in vals else v * vals["th"]
            box = bmcmod.InitialBox.point(gap_m=gap, v_host_mps=v, v_lead_mps=v - cl)
            res = bmcmod.bmc(cages, box, vals["mu"], lead=bmcmod.LeadBounds(a_min_mps2=-vals["decel"]),
                             config=cfg, replay_dir=out_dir / "counterexample")
            if json_out:
                print(json.dumps(res.to_json(), indent=2))
            else:
                print(bmcmod.render_result(res))
            verdicts = [res.verdict]
        else:
            base = envmod.ENVELOPE_CONFIG
            cfg = replace(base, horizon_steps=steps, z3_rlimit=base.z3_rlimit if z3_rlimit is None else z3_rlimit,
                          paving_budget=base.paving_budget if paving_budget is None else paving_budget,
                          guard_s=guard)
            with Progress(console=err, transient=True, disable=json_out) as prog:
                task = prog.add_task("envelope cells", total=None)
                result = envmod.run_envelope(cages, config=cfg, out_dir=out_dir, jobs=jobs, use_cache=cache,
                                             progress=lambda k, n: prog.update(task, completed=k, total=n))
            envmod.plot_envelope(result, out_dir / "envelope.png")
            still = [] if not standstill else envmod.standstill(
                cages, result.grid.friction, out_dir=out_dir, config=replace(bmcmod.BmcConfig(), guard_s=guard))
            if json_out:
                print(json.dumps(result.to_json() | {"standstill": still}, indent=2))
            else:
                print(envmod.render_summary(result), end="")
                if still:
                    print(envmod.render_standstill(still), end="")
                err.print(f"wrote {out_dir}/envelope.json, envelope.png" + (", standstill.json" if still else ""),
                          highlight=False, markup=False)
            verdicts = [c.verdict for c in result.cells] + [ProofVerdict(r["verdict"]) for r in still]
            if evidence:
                from cageverify import records

                counts = result.counts()
                checks = [{"name": f"standstill at mu {float(Fraction(r['friction'])):g}", "verdict": r["verdict"],
                           "detail": envmod.render_standstill([r]).splitlines()[1].strip()} for r in still]
                _evidence(records.envelope, evidence, out_dir / "envelope.json",
                          {v.value: counts.get(v, 0) for v in ProofVerdict} | {"cells": len(result.cells),
                                                                           "checks": checks},
                          spec=cages, command=sys.argv,
                          images={str(out_dir / "envelope.png"): "the envelope: proved, refuted, unknown cells"},
                          budgets={"per_cell": bmcmod.budget_json(cfg),
                                   "standstill": bmcmod.budget_json(replace(bmcmod.BmcConfig(), guard_s=guard))},
                          reproducible=all(c.reproducible for c in result.cells)
                          and all(r.get("reproducible", True) for r in still))
    except InputError as e:
        _fail(e)
    if ProofVerdict.ERROR in verdicts:
        raise typer.Exit(3)
    raise typer.Exit(1 if ProofVerdict.REFUTED in verdicts else 3 if ProofVerdict.UNKNOWN in verdicts else 0)


def _keyvals(text: str, option: str, keys: tuple[str, ...]) -> dict[str, Fraction]:
    """``k=v,k=v`` with exactly ``keys``, values exact decimals."""
    out: dict[str, Fraction] = {}
    for part in text.split(","):
        k, sep, v = part.partition("=")
        k = k.strip()
        if not sep or k not in keys:
            raise InputError(None, option, f"expected {','.join(f'{x}=...' for x in keys)}, got {part.strip()!r}")
        out[k] = parse_fraction(v, None, f"{option} {k}")
    missing = [k for k in keys if k not in out]
    if missing:
        raise InputError(None, option, f"missing {', '.join(missing)}")
    return out


@app.command()
def rss(
    spec: SpecArg = None,
    friction: Annotated[str, typer.Option(help="Friction values, comma-separated (default the paper's range "
                                          "0.4, 0.5, ..., 1.0).")] = "0.4,0.5,0.6,0.7,0.8,0.9,1.0",
    v_host_min: Annotated[float, typer.Option(help="Lowest host speed of the domain [m/s] (a stopped host has "
                                              "TH = inf: see the README).", min=0, max=1000,
                                              callback=_finite)] = 0.0,
    v_max: Annotated[float, typer.Option(help="Highest host and lead speed of the domain [m/s].", min=0,
                                                           max=1000, callback=_finite)] = 40.0,
    json_out: Annotated[bool, typer.Option("--json", help="Print the checks as JSON.")] = False,
    rlimit: RlimitOpt = _RLIMIT,
    timeout: GuardOpt = _GUARD_S,
    evidence: EvidenceOpt = None,
) -> None:
    """Prove or refute: wherever the cage leaves the policy alone, the gap is at least RSS's safe distance."""
    from fractions import Fraction

    from cageverify import spec as specmod
    from cageverify.analysis import rss as rssmod

    try:
        cages = specmod.resolve(spec)
        mus = [parse_fraction(m, None, "--friction") for m in friction.split(",") if m.strip()]
        domain = rssmod.SpeedDomain(v_host_min_mps=Fraction(str(v_host_min)), v_host_max_mps=Fraction(str(v_max)),
                                    v_lead_max_mps=Fraction(str(v_max)))
        sweep = rssmod.cage_vs_rss_sweep(cages, mus, domain=domain, rlimit=rlimit, guard_s=timeout)
    except InputError as e:
        _fail(e)
    except ValueError as e:
        _fail(InputError(None, "--v-host-min", str(e)))
    if evidence:
        from cageverify import records

        _evidence(records.rss, evidence, sweep, spec=cages, command=sys.argv,
                  budgets={"z3_rlimit": sweep.rlimit, "guard_s": timeout}, reproducible=sweep.reproducible)
    if json_out:
        print(json.dumps(sweep.to_json(), indent=2))
    else:
        print(rssmod.render(sweep), end="")
    raise typer.Exit(sweep.exit_code)


@app.command()
def repair(
    spec: SpecArg = None,
    output: Annotated[Path | None, typer.Option("--out", "-o", help="Write the repaired spec (TOML) here.")] = None,
    with_rss: Annotated[bool, typer.Option("--rss", help="Also require RSS's safe distance wherever the "
                                           "repaired cage does not brake (paper's friction range).")] = False,
    knot_step: Annotated[str, typer.Option(help="Knot spacing of the repaired cages [s] (a ramp is at least "
                                           "this wide).")] = "1/20",
    json_out: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
    rlimit: RlimitOpt = _RLIMIT,
    timeout: GuardOpt = _GUARD_S,
    evidence: EvidenceOpt = None,
) -> None:
    """The least intrusive continuous, monotone cage that never brakes less (cvxpy), proved in full."""
    from cageverify import spec as specmod
    from cageverify.analysis import repair as repmod
    from cageverify.analysis.rss import RssParams

    if output is not None:
        _writable_dir(output.parent, "--out")
    _writable_dir(evidence, "--evidence")
    try:
        cages = specmod.resolve(spec)
        req = repmod.RssRequirement(RssParams()) if with_rss else None
        step = parse_fraction(knot_step, None, "--knot-step")
        if not Fraction(1, 1000) <= step <= 3:  # finer knots than 1 ms only cost time; 3 s spans the TH range
            raise InputError(None, "--knot-step", f"must be between 1/1000 and 3 s, got {knot_step.strip()}")
        res = repmod.repair(cages, rss=req, knot_step=step, out=output, rlimit=rlimit, guard_s=timeout)
    except InputError as e:
        _fail(e)
    except repmod.SolverError as e:
        _internal(e)
    if evidence:
        from cageverify import records

        _evidence(records.repair, evidence, res, spec=cages, command=sys.argv,
                  budgets={"z3_rlimit": rlimit, "guard_s": timeout},
                  reproducible=res.proof is None or res.proof.reproducible)
    if json_out:
        print(json.dumps(res.to_json(), indent=2))
    else:
        print(repmod.render(res), end="")
    raise typer.Exit(0 if res.proved_in_full else 1)


@app.command()
def lipschitz(
    policy: Annotated[list[Path], typer.Argument(help="Policy folders (e.g. training/runs/ddpg_sc/seed0/policy).")],
    samples: Annotated[int, typer.Option(help="Observations sampled for the lower bound.", min=1)] = 10000,
    seed: Annotated[int, typer.Option(help="Seed of the samples.")] = 0,
    json_out: Annotated[bool, typer.Option("--json", help="Print the reports as JSON.")] = False,
) -> None:
    """Certified Lipschitz bounds (LipSDP) of trained actors' feed-forward parts, beside naive and sampled ones."""
    from cageverify.analysis import lipschitz as lipmod

    try:
        reports = [lipmod.lipschitz_report(p, samples=samples, seed=seed) for p in policy]
    except InputError as e:
        _fail(e)
    except lipmod.LipschitzSolverError as e:
        _internal(e)
    if json_out:
        print(json.dumps(reports, indent=2))
    else:
        print(lipmod.render(reports), end="")


def _mount_report() -> None:
    from cageverify.report.cli import recheck_cmd, record, report_app

    app.add_typer(report_app, name="report")
    app.command("recheck", help="Re-run every evidence record's command (= report recheck).")(recheck_cmd)
    app.command("record", context_settings={"allow_extra_args": True, "ignore_unknown_options": True})(record)


_mount_report()


def main(argv: list[str] | None = None) -> None:
    """The console script: every way out is an exit code and at most one line on stderr.

    A usage error (unknown option, a value of the wrong type) is one line and exit 2; an
    exception no command turned into a finding is a bug in cageverify, shown as one line
    and exit 3 (``CAGEVERIFY_DEBUG=1`` shows its traceback)."""
    import os

    try:
        code = app(args=argv, standalone_mode=False)
    except typer.TyperException as e:  # typer's own click: usage errors, bad parameters
        message = e.format_message()
        ctx = getattr(e, "ctx", None)
        if not message and ctx is not None:  # no arguments at all: the help, as click shows it
            out.print(ctx.get_help(), highlight=False, markup=False, emoji=False)
            sys.exit(2)
        where = f"{ctx.command_path}: " if ctx is not None else ""
        err.print(f"error: {_printable(where + message)}", highlight=False, soft_wrap=True, markup=False,
                  emoji=False)
        sys.exit(e.exit_code if e.exit_code in (1, 2, 3) else 2)
    except (typer.Abort, KeyboardInterrupt):
        err.print("interrupted", highlight=False, markup=False)
        sys.exit(130)
    except Exception as e:  # the last line of defence: never a traceback
        if os.environ.get("CAGEVERIFY_DEBUG"):
            raise
        err.print(f"internal error: {_printable(type(e).__name__ + ': ' + str(e))[:500]} (a bug in cageverify: "
                  "rerun with CAGEVERIFY_DEBUG=1 for the traceback)", highlight=False, soft_wrap=True,
                  markup=False, emoji=False)
        sys.exit(3)
    sys.exit(code if isinstance(code, int) else 0)


if __name__ == "__main__":
    main()
