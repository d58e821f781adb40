"""`cageverify evaluate naturalistic|ncap|adversarial`: the test campaigns, in shards."""

import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, TypeVar

import typer

from cageverify.cli.common import (
    AddressOpt,
    BackendOpt,
    EvidenceOpt,
    JobsOpt,
    SpecOpt,
    ensure_output_dir,
    exit_bad_input,
    exit_code,
    lock_output_dir,
    note,
    progress_bar,
    write_evidence,
)
from cageverify.errors import InputError

if TYPE_CHECKING:
    from cageverify.campaign.policies import PolicyRef

evaluate_app = typer.Typer(no_args_is_help=True, rich_markup_mode=None, help="Test campaigns on any policy: naturalistic, adversarial, "
                           "Euro NCAP. Campaigns run in shards (local processes or Ray) and resume.")

ShippedOpt = Annotated[bool, typer.Option("--shipped", help="Add the IDM, every shipped model "
                                           "(training/runs/*/seed*) and the A2C baseline (training/baselines).")]
PolicyArgs = Annotated[list[str] | None, typer.Argument(
    help="Policies: 'idm', a policy folder (training/runs/ddpg_sc/seed0/policy), or an ONNX card (.toml); "
         "optionally labelled: ddpg_sc=training/runs/ddpg_sc/seed0/policy.", show_default=False)]
FreshOpt = Annotated[bool, typer.Option("--fresh", help="Discard finished shards in OUT and start over.")]

T = TypeVar("T")


def parse_policy_refs(refs: list[str], shipped: bool = False) -> list["PolicyRef"]:
    """The policies named (and the shipped ones): an unknown one, none, or two under one
    label are bad input."""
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


def run_campaign(ctx: typer.Context, out_dir: Path, quiet: bool,
                 run: Callable[[Callable[[int, int, str], None]], T]) -> T:
    """Run a campaign into its folder (made and locked for the command) with a progress bar
    over its shards; bad input is one line and exit 2."""
    ensure_output_dir(out_dir, "--out")
    lock_output_dir(ctx, out_dir, "--out")
    try:
        with progress_bar("shards", quiet=quiet) as update:
            return run(lambda done, total, key: update(done, total, f"shards ({key})"))
    except InputError as e:
        exit_bad_input(e)


@evaluate_app.command("naturalistic")
def naturalistic(
    ctx: typer.Context,
    policy: PolicyArgs = None,
    shipped: ShippedOpt = False,
    out_dir: Annotated[Path, typer.Option("--out", "-o", help="Campaign folder: shards, traces, table.{md,csv,json}.")]
    = Path("campaigns/naturalistic"),
    spec: SpecOpt = None,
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
    from cageverify.campaign import naturalistic as campaign

    rows = run_campaign(ctx, out_dir, json_out, lambda progress: campaign.evaluate(
        parse_policy_refs(policy or [], shipped), specmod.resolve(spec), out_dir, cage_enabled=cage,
        episodes=episodes, shard_size=shard_size, traces=traces, backend=backend, jobs=jobs, address=address,
        fresh=fresh, progress=progress))
    if evidence:
        from cageverify import records
        from cageverify.campaign.results import NaturalisticCampaign

        write_evidence(lambda: records.naturalistic(evidence, NaturalisticCampaign.read(out_dir), cage_enabled=cage,
                                                    spec=spec, command=sys.argv))
    if json_out:
        print((out_dir / "table.json").read_text(encoding="utf-8"), end="")
    else:
        print((out_dir / "table.md").read_text(encoding="utf-8"))
        note(f"wrote {out_dir}/table.md, table.csv, table.json", stderr=True)
    raise typer.Exit(exit_code(not r["metrics"]["collisions"] for r in rows))


@evaluate_app.command("ncap")
def ncap(
    ctx: typer.Context,
    policy: PolicyArgs = None,
    shipped: ShippedOpt = False,
    out_dir: Annotated[Path, typer.Option("--out", "-o", help="Campaign folder: shards, ncap.md, ncap.json.")]
    = Path("campaigns/ncap"),
    spec: SpecOpt = None,
    backend: BackendOpt = "local", jobs: JobsOpt = 2, address: AddressOpt = None, fresh: FreshOpt = False,
    json_out: Annotated[bool, typer.Option("--json", help="Print ncap.json instead of the tables.")] = False,
    evidence: EvidenceOpt = None,
) -> None:
    """Euro NCAP AEB Car-to-Car Rear (CCRs, CCRm, CCRb), every policy, cage off and on."""
    from cageverify import spec as specmod
    from cageverify.campaign import ncap as campaign

    doc = run_campaign(ctx, out_dir, json_out, lambda progress: campaign.evaluate(
        parse_policy_refs(policy or [], shipped), specmod.resolve(spec), out_dir, backend=backend, jobs=jobs,
        address=address, fresh=fresh, progress=progress))
    if evidence:
        from cageverify import records
        from cageverify.campaign.results import NcapCampaign

        write_evidence(lambda: records.ncap(evidence, NcapCampaign.read(out_dir), spec=spec, command=sys.argv))
    print((out_dir / ("ncap.json" if json_out else "ncap.md")).read_text(encoding="utf-8"), end="")
    # a finding when the cage-protected vehicle hits the target (the policy alone is reported, not judged)
    raise typer.Exit(exit_code(not r["impact"] for p in doc["policies"].values() for r in p.get("cage_on", [])))


@evaluate_app.command("adversarial")
def adversarial(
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
    from cageverify.campaign import adversarial as campaign

    def run(progress: Callable[[int, int, str], None]) -> list[dict[str, Any]]:
        specmod.resolve(spec)
        return campaign.evaluate(
            parse_policy_refs(policy or []), out_dir, speed_ranges=[r.strip() for r in ranges.split(",") if r.strip()],
            adversaries=adversaries, episodes=episodes,
            config={"episode_steps": episode_steps, "cage_enabled": cage, "spec": spec},
            backend=backend, jobs=jobs, address=address, fresh=fresh, progress=progress)

    rows = run_campaign(ctx, out_dir, json_out, run)
    if evidence:
        from cageverify import records
        from cageverify.campaign.results import AdversarialCampaign

        write_evidence(lambda: records.adversarial(evidence, AdversarialCampaign.read(out_dir), command=sys.argv))
    if json_out:
        print((out_dir / "adversarial.json").read_text(encoding="utf-8"), end="")
    else:
        print(campaign.render_markdown(rows))
        note(f"wrote {out_dir}/adversarial.md, adversarial.json and the figures", stderr=True)
    raise typer.Exit(exit_code(not sum(r["collisions"]) for r in rows))
