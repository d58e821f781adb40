"""`cageverify envelope`, `invariant`, `rss`, `repair` and `lipschitz`: the closed loop and the
policies analysed (bounded model checking, unbounded induction, RSS, the repaired cage,
Lipschitz bounds)."""

import json
import sys
from fractions import Fraction
from pathlib import Path
from typing import Annotated, Any

import typer

from cageverify.cli.common import (
    DEFAULT_GUARD_S,
    DEFAULT_RLIMIT,
    AddressOpt,
    BackendOpt,
    EvidenceOpt,
    GuardOpt,
    JobsOpt,
    RlimitOpt,
    SpecArg,
    ensure_output_dir,
    exit_bad_input,
    exit_code,
    exit_unanswered,
    note,
    progress_bar,
    refuse_non_finite,
    write_evidence,
)
from cageverify.errors import InputError
from cageverify.io import parse_fraction


def with_search(cfg: Any, cem_rounds: int | None, gradient_steps: int) -> Any:
    """A query's configuration with the CLI's falsifying searches: the envelope's
    cross-entropy search (512 candidates a round over 10 segments) and the descent asked for."""
    from dataclasses import replace

    from cageverify.analysis.envelope import ENVELOPE_CONFIG as base

    return replace(cfg, cem_rounds=base.cem_rounds if cem_rounds is None else cem_rounds,
                   cem_population=base.cem_population, cem_segments=base.cem_segments,
                   gradient_steps=gradient_steps)


def envelope(
    spec: SpecArg = None,
    out_dir: Annotated[Path, typer.Option("--out", "-o", help="envelope.json, envelope.png and every "
                                          "counterexample (scenario.toml + actions.npy).")] = Path("envelope"),
    at: Annotated[str | None, typer.Option(help="One query instead of the grid: v=25,th=2,closing=0,mu=0.8,"
                                           "decel=6 (host speed [m/s], headway [s], closing speed [m/s], "
                                           "friction, lead's maximum deceleration [m/s^2]); gap=3 [m] instead "
                                           "of th= for a host at rest (v=0); optionally a=-1 (the host's "
                                           "initial acceleration [m/s^2], default 0). v, th, gap, closing and "
                                           "a take ranges lo:hi, and so does decel (the lead braking down to any "
                                           "limit in it: the hardest covers them all) (a cell: proved for every state in it, or the "
                                           "largest proved sub-cells reported).")] = None,
    horizon: Annotated[float, typer.Option(help="Horizon [s] (at 25 Hz).", min=0.04, max=3600.0,
                                           callback=refuse_non_finite)] = 10.0,
    z3_rlimit: Annotated[int | None, typer.Option("--z3-rlimit", help="z3 work budget per query, in resource "
                                                  "units (default: 150000 for --at, 15000 per grid cell).",
                                                  min=1)] = None,
    paving_budget: Annotated[int | None, typer.Option("--paving-budget", help="Box-paving work budget per "
                                                      "query, in work units: 1 per box mapped, 64 per pass (default: "
                                                      "100000 for --at, 6000 per grid cell; 0: no paving).",
                                                      min=0)] = None,
    zonotope_runs: Annotated[int | None, typer.Option("--zonotope-runs", help="Zonotope reachability budget per "
                                                      "query, in runs (a run maps one cell through the horizon; "
                                                      "a cell that fails is split): default 32; 0: not tried.",
                                                      min=0)] = None,
    cem_rounds: Annotated[int | None, typer.Option("--cem-rounds", help="Rounds of the cross-entropy search per "
                                                   "query, 512 candidates each (default 24; 0: none).",
                                                   min=0, max=4096)] = None,
    gradient_steps: Annotated[int, typer.Option("--gradient-steps", help="Gradient-descent steps per query from the "
                                                "cross-entropy search's 16 best candidates, through the torch "
                                                "backend of the step (default 0: none; about 1.5 s a step).",
                                                min=0, max=100_000)] = 0,
    guard: Annotated[float | None, typer.Option("--guard", help="Outer wall-clock guard per query, in seconds (default: "
                                                "none). A verdict it cuts short is unknown and flagged not "
                                                "reproducible.", min=0.01, max=1e6,
                                                callback=refuse_non_finite)] = None,
    policy: Annotated[Path | None, typer.Option("--policy", help="A policy to put in the loop instead of the "
                                                "adversarial policy, for one --at cell or the grid: a shipped "
                                                "policy folder or an ONNX controller's card (or its .onnx with the "
                                                "card beside it); feed-forward networks only (the shallow actors, "
                                                "ONNX MLPs).")] = None,
    cage_on: Annotated[bool, typer.Option("--cage/--no-cage", help="With --policy: the cage on (default) or off.")
                       ] = True,
    speeds: Annotated[str | None, typer.Option(help="The grid's host speeds [m/s], comma-separated "
                                               "(default 10,15,20,25,30).")] = None,
    headways: Annotated[str | None, typer.Option(help="The grid's time headways [s] (default 1,1.5,2,2.5,3).")
                        ] = None,
    closings: Annotated[str | None, typer.Option(help="The grid's closing speeds v_host - v_lead [m/s] "
                                                 "(default -3,0,3).")] = None,
    frictions: Annotated[str | None, typer.Option(help="The grid's frictions (default 0.4,0.6,0.8,1).")] = None,
    decels: Annotated[str | None, typer.Option(help="The grid's lead decelerations [m/s^2] (default 3,6).")
                      ] = None,
    backend: BackendOpt = "local",
    address: AddressOpt = None,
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

    from cageverify import spec as specmod
    from cageverify.analysis import bmc as bmcmod
    from cageverify.analysis import envelope as envmod
    from cageverify.prover.engine import ProofVerdict

    ensure_output_dir(out_dir, "--out")
    steps = max(1, round(horizon * 25))  # the paper's 25 Hz
    try:
        if policy is not None and gradient_steps:
            raise InputError(None, "--gradient-steps", "not with --policy: the policy chooses the actions, and the "
                                                       "lead's sequence is searched by the cross-entropy search")
        cages = specmod.resolve(spec)
        if at is not None:
            keys = ("v", "gap", "closing", "mu", "decel") if "gap=" in at.replace(" ", "") else \
                ("v", "th", "closing", "mu", "decel")
            vals = parse_ranges(at, "--at", keys, optional=("a",), ranged=("v", "th", "gap", "closing", "a", "decel"))
            d = bmcmod.BmcConfig()
            cfg = with_search(replace(d, horizon_steps=steps, z3_rlimit=d.z3_rlimit if z3_rlimit is None else z3_rlimit,
                                      paving_budget=d.paving_budget if paving_budget is None else paving_budget,
                                      guard_s=guard,
                                      zonotope_runs=d.zonotope_runs if zonotope_runs is None else zonotope_runs),
                              cem_rounds, gradient_steps)
            box = bmcmod.InitialBox(v_host_mps=vals["v"], closing_mps=vals["closing"],
                                    a_host_mps2=vals.get("a", (Fraction(0), Fraction(0))),
                                    gap_m=vals.get("gap"), time_headway_s=vals.get("th"))
            # a range of braking limits: the lead may brake down to any limit in it, so its
            # accelerations are those of the hardest limit (a proof covers every limit, a
            # counterexample is for some limit in the range, as for every ranged key)
            mu, decel = vals["mu"][0], vals["decel"][1]
            if policy is not None:
                from cageverify.analysis.bmc.policy import bmc_policy, load_loop_policy

                loaded = load_loop_policy(policy)  # a network it cannot bound refused: the file named
                res = bmc_policy(cages, box, mu, loaded, cage=cage_on,
                                 lead=bmcmod.LeadBounds(a_min_mps2=-decel), config=cfg,
                                 replay_dir=out_dir / "counterexample")
                print(json.dumps(res.to_json(), indent=2) if json_out else bmcmod.render_result(res))
                raise typer.Exit(exit_code([res.verdict]))
            res = bmcmod.bmc(cages, box, mu, lead=bmcmod.LeadBounds(a_min_mps2=-decel),
                             config=cfg, replay_dir=out_dir / "counterexample")
            if json_out:
                print(json.dumps(res.to_json(), indent=2))
            else:
                print(bmcmod.render_result(res))
            verdicts = [res.verdict]
        else:
            if policy is None and not cage_on:
                raise InputError(None, "--no-cage", "the cage can be taken off only with a policy in the loop "
                                                    "(--policy): the adversarial policy without a cage collides "
                                                    "at once")
            dflt = envmod.EnvelopeGrid()
            grid = envmod.EnvelopeGrid(
                v_host_mps=dflt.v_host_mps if speeds is None else parse_list(speeds, "--speeds"),
                time_headway_s=dflt.time_headway_s if headways is None else parse_list(headways, "--headways"),
                closing_mps=dflt.closing_mps if closings is None else parse_list(closings, "--closings"),
                friction=dflt.friction if frictions is None else parse_list(frictions, "--frictions"),
                lead_decel_mps2=dflt.lead_decel_mps2 if decels is None else parse_list(decels, "--decels"))
            base = envmod.ENVELOPE_CONFIG
            cfg = with_search(replace(base, horizon_steps=steps,
                                      z3_rlimit=base.z3_rlimit if z3_rlimit is None else z3_rlimit,
                                      paving_budget=base.paving_budget if paving_budget is None else paving_budget,
                                      guard_s=guard,
                                      zonotope_runs=base.zonotope_runs if zonotope_runs is None else zonotope_runs),
                              cem_rounds, gradient_steps)
            with progress_bar("envelope cells", quiet=json_out) as progress:
                result = envmod.run_envelope(cages, grid=grid, config=cfg, out_dir=out_dir, jobs=jobs,
                                             use_cache=cache, progress=progress, backend=backend, address=address,
                                             policy=policy, cage=cage_on)
            envmod.plot_envelope(result, out_dir / "envelope.png")
            still = [] if not standstill or policy is not None else envmod.standstill(
                cages, result.grid.friction, out_dir=out_dir, config=replace(bmcmod.BmcConfig(), guard_s=guard))
            if json_out:
                print(json.dumps(result.to_json() | {"standstill": still}, indent=2))
            else:
                print(envmod.render_summary(result), end="")
                if still:
                    print(envmod.render_standstill(still), end="")
                note(f"wrote {out_dir}/envelope.json, envelope.png" + (", standstill.json" if still else ""),
                     stderr=True)
            verdicts = [c.verdict for c in result.cells] + [ProofVerdict(r["verdict"]) for r in still]
            if evidence:
                from cageverify import records

                counts = result.counts()
                checks = [{"name": f"standstill at mu {float(Fraction(r['friction'])):g}", "verdict": r["verdict"],
                           "detail": envmod.render_standstill([r]).splitlines()[1].strip()} for r in still]
                write_evidence(records.envelope, evidence, out_dir / "envelope.json",
                               {v.value: counts.get(v, 0) for v in ProofVerdict} | {"cells": len(result.cells),
                                                                                "checks": checks},
                               spec=cages, command=sys.argv,
                               images={str(out_dir / "envelope.png"): "the envelope: proved, refuted, unknown cells"},
                               budgets={"per_cell": bmcmod.budget_json(cfg),
                                        "standstill": bmcmod.budget_json(replace(bmcmod.BmcConfig(), guard_s=guard))},
                               reproducible=all(c.reproducible for c in result.cells)
                               and all(r.get("reproducible", True) for r in still),
                               policy=result.policy, cage=cage_on)
    except InputError as e:
        exit_bad_input(e)
    raise typer.Exit(exit_code(verdicts))


def parse_ranges(text: str, option: str, keys: tuple[str, ...], *, optional: tuple[str, ...] = (),
                 ranged: tuple[str, ...] = ()) -> dict[str, tuple[Fraction, Fraction]]:
    """``k=v,k=lo:hi`` with exactly ``keys`` (and any of ``optional``): exact decimals, a
    range ``lo:hi`` only for the keys in ``ranged``."""
    out: dict[str, tuple[Fraction, Fraction]] = {}
    allowed = keys + optional
    for part in text.split(","):
        k, sep, v = part.partition("=")
        k = k.strip()
        if not sep or k not in allowed:
            raise InputError(None, option, f"expected {','.join(f'{x}=...' for x in keys)}, got {part.strip()!r}")
        if k in out:
            raise InputError(None, f"{option} {k}", "given twice")
        lo_s, colon, hi_s = v.partition(":")
        if colon and k not in ranged:
            why = ("the step is traced at one friction" if k == "mu" else
                   "a single value")
            raise InputError(None, f"{option} {k}", f"takes one value, not a range ({why})")
        lo = parse_fraction(lo_s, None, f"{option} {k}")
        hi = parse_fraction(hi_s, None, f"{option} {k}") if colon else lo
        if lo > hi:
            raise InputError(None, f"{option} {k}", f"empty range {lo}:{hi}")
        out[k] = (lo, hi)
    missing = [k for k in keys if k not in out]
    if missing:
        raise InputError(None, option, f"missing {', '.join(missing)}")
    return out


def parse_list(text: str, option: str) -> tuple[Fraction, ...]:
    """``a,b,c``: exact decimals (the grid checks them further)."""
    parts = [x for x in text.split(",") if x.strip()]
    if not parts:
        raise InputError(None, option, "expected comma-separated numbers")
    return tuple(parse_fraction(x, None, option) for x in parts)


def parse_keyvals(text: str, option: str, keys: tuple[str, ...]) -> dict[str, Fraction]:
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


def invariant(
    spec: SpecArg = None,
    frictions: Annotated[str, typer.Option(help="Frictions, comma-separated.")] = "0.4,0.6,0.8,1",
    decels: Annotated[str, typer.Option(help="The lead's largest decelerations [m/s^2], comma-separated.")] = "3,6",
    margin: Annotated[str, typer.Option(help="The candidate's margin [m] at standstill.")] = "0.5",
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Write the rows as JSON to this file.")] = None,
    rlimit: Annotated[int, typer.Option("--z3-rlimit", help="z3 work budget per check, in resource units.",
                                        min=1)] = 20_000_000,
    json_out: Annotated[bool, typer.Option("--json", help="Print the rows as JSON.")] = False,
) -> None:
    """Safety forever: is the stopping-distance candidate an inductive invariant of the caged loop,
    for any action and lead acceleration (z3, exact)? Proved: no collision ever from inside it."""
    from cageverify import spec as specmod
    from cageverify.analysis import bmc as bmcmod
    from cageverify.io import atomic_write_text

    if out is not None:
        ensure_output_dir(out.parent, "--out")
    try:
        cages = specmod.resolve(spec)
        mus, ds = parse_list(frictions, "--frictions"), parse_list(decels, "--decels")
        g0 = parse_fraction(margin, None, "--margin")
        rows, verdicts = [], []
        for mu in mus:
            for d in ds:
                lead = bmcmod.LeadBounds(a_min_mps2=-d)
                r = bmcmod.check_invariant(cages, bmcmod.stopping_candidate(mu, lead, margin_m=g0), mu, lead=lead,
                                           rlimit=rlimit)
                rows.append({"spec": cages.name, "spec_sha256": cages.sha256, "lead_decel_mps2": str(d), **r.to_json()})
                verdicts.append(r.verdict)
                if not json_out:
                    print(f"mu {float(mu):g}, lead decel {float(d):g}: " + bmcmod.render_invariant(r), end="")
        if out is not None:
            atomic_write_text(out, json.dumps(rows, indent=1) + "\n")
        if json_out:
            print(json.dumps(rows, indent=2))
    except InputError as e:
        exit_bad_input(e)
    raise typer.Exit(exit_code(verdicts))


def rss(
    spec: SpecArg = None,
    friction: Annotated[str, typer.Option(help="Friction values, comma-separated (default the paper's range "
                                          "0.4, 0.5, ..., 1.0).")] = "0.4,0.5,0.6,0.7,0.8,0.9,1.0",
    v_host_min: Annotated[float, typer.Option(help="Lowest host speed of the domain [m/s] (a stopped host has "
                                              "TH = inf: see the README).", min=0, max=1000,
                                              callback=refuse_non_finite)] = 0.0,
    v_max: Annotated[float, typer.Option(help="Highest host and lead speed of the domain [m/s].", min=0,
                                                           max=1000, callback=refuse_non_finite)] = 40.0,
    json_out: Annotated[bool, typer.Option("--json", help="Print the checks as JSON.")] = False,
    rlimit: RlimitOpt = DEFAULT_RLIMIT,
    timeout: GuardOpt = DEFAULT_GUARD_S,
    evidence: EvidenceOpt = None,
) -> None:
    """Prove or refute: wherever the cage leaves the policy alone, the gap is at least RSS's safe distance."""
    from cageverify import spec as specmod
    from cageverify.analysis import rss as rssmod

    try:
        cages = specmod.resolve(spec)
        mus = [parse_fraction(m, None, "--friction") for m in friction.split(",") if m.strip()]
        domain = rssmod.SpeedDomain(v_host_min_mps=Fraction(str(v_host_min)), v_host_max_mps=Fraction(str(v_max)),
                                    v_lead_max_mps=Fraction(str(v_max)))
        sweep = rssmod.cage_vs_rss_sweep(cages, mus, domain=domain, rlimit=rlimit, guard_s=timeout)
    except InputError as e:
        exit_bad_input(e)
    except ValueError as e:
        exit_bad_input(InputError(None, "--v-host-min", str(e)))
    if evidence:
        from cageverify import records

        write_evidence(records.rss, evidence, sweep, spec=cages, command=sys.argv,
                       budgets={"z3_rlimit": sweep.rlimit, "guard_s": timeout}, reproducible=sweep.reproducible)
    if json_out:
        print(json.dumps(sweep.to_json(), indent=2))
    else:
        print(rssmod.render(sweep), end="")
    raise typer.Exit(exit_code((c.verdict for c in sweep.checks), undecided_outweighs_finding=True))


def repair(
    spec: SpecArg = None,
    output: Annotated[Path | None, typer.Option("--out", "-o", help="Write the repaired spec (TOML) here.")] = None,
    with_rss: Annotated[bool, typer.Option("--rss", help="Also require RSS's safe distance wherever the "
                                           "repaired cage does not brake (paper's friction range).")] = False,
    knot_step: Annotated[str, typer.Option(help="Knot spacing of the repaired cages [s] (a ramp is at least "
                                           "this wide).")] = "1/20",
    json_out: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
    rlimit: RlimitOpt = DEFAULT_RLIMIT,
    timeout: GuardOpt = DEFAULT_GUARD_S,
    evidence: EvidenceOpt = None,
) -> None:
    """The least intrusive continuous, monotone cage that never brakes less (cvxpy), proved in full."""
    from cageverify import spec as specmod
    from cageverify.analysis import repair as repmod
    from cageverify.analysis.rss import RssParams

    if output is not None:
        ensure_output_dir(output.parent, "--out")
    ensure_output_dir(evidence, "--evidence")
    try:
        cages = specmod.resolve(spec)
        req = repmod.RssRequirement(RssParams()) if with_rss else None
        step = parse_fraction(knot_step, None, "--knot-step")
        if not Fraction(1, 1000) <= step <= 3:  # finer knots than 1 ms only cost time; 3 s spans the TH range
            raise InputError(None, "--knot-step", f"must be between 1/1000 and 3 s, got {knot_step.strip()}")
        res = repmod.repair(cages, rss=req, knot_step=step, out=output, rlimit=rlimit, guard_s=timeout)
    except InputError as e:
        exit_bad_input(e)
    except repmod.SolverError as e:
        exit_unanswered(e)
    if evidence:
        from cageverify import records

        write_evidence(records.repair, evidence, res, spec=cages, command=sys.argv,
                       budgets={"z3_rlimit": rlimit, "guard_s": timeout},
                       reproducible=res.proof is None or res.proof.reproducible)
    if json_out:
        print(json.dumps(res.to_json(), indent=2))
    else:
        print(repmod.render(res), end="")
    raise typer.Exit(exit_code([res.proved_in_full]))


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
        exit_bad_input(e)
    except lipmod.LipschitzSolverError as e:
        exit_unanswered(e)
    if json_out:
        print(json.dumps(reports, indent=2))
    else:
        print(lipmod.render(reports), end="")
