"""The records of the test campaigns: naturalistic, adversarial and Euro NCAP, each about
the policies it ran (checked unchanged since), the scenarios and the code."""

from __future__ import annotations

import math
import numbers
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from cageverify import evidence as ev
from cageverify.evidence import Check, Evidence, Kind, Table, Verdict
from cageverify.records.common import (
    RecordError,
    campaign_manifest,
    check_same_spec,
    code_roles,
    package_path,
    read_result_json,
    resolve_spec,
    spec_file,
    write_record,
)

if TYPE_CHECKING:
    from cageverify.campaign.results import AdversarialCampaign, NaturalisticCampaign, NcapCampaign
    from cageverify.spec import CageSpec


def _round(x: object, nd: int) -> float | int | str:
    """A table or figure value: rounded to ``nd`` decimals (an integer for 0), "n/a" when
    absent or not finite."""
    if isinstance(x, bool):
        return int(x)
    if isinstance(x, numbers.Integral):
        return int(x)
    if not isinstance(x, numbers.Real) or not math.isfinite(float(x)):
        return "n/a"
    return round(float(x), nd) if nd else round(float(x))


def _policy_files(label: str, target: str) -> dict[str, Path]:
    """The files a policy reference runs: ``policy.<label>`` (the weights) and, for an
    exported policy or an ONNX model, ``policy.<label>.card``. The IDM is code (sim/)."""
    if target == "idm":
        return {}
    p = Path(target)
    role = f"policy.{label}"
    if p.is_dir() or p.name == "policy.json":
        folder = p if p.is_dir() else p.parent
        out = {role: folder / "policy.pt" if (folder / "policy.pt").exists() else folder}
        if (folder / "policy.json").exists():
            out[f"{role}.card"] = folder / "policy.json"
        return out
    if p.suffix == ".toml":
        from cageverify.onnx_policy import load_card

        card, _ = load_card(p)
        return {role: card.model_path, f"{role}.card": p}
    return {role: p}


def _campaign_policies(out_dir: Path, labels: Iterable[str]) -> dict[str, Path]:
    """The policies behind a campaign's labels, read from its shard files (their
    parameters name each policy), each checked to be unchanged since it ran."""
    from cageverify.campaign import policies

    wanted = list(dict.fromkeys(labels))
    targets: dict[str, tuple[str, str]] = {}  # label -> (reference text, sha256 it ran with)
    shard_dir = out_dir / "shards"
    for f in sorted(shard_dir.glob("*.json")):
        doc = read_result_json(f, "campaign shard")
        params = doc.get("params") if isinstance(doc, dict) else None
        if not isinstance(params, dict) or params.get("label") not in wanted:
            continue
        targets.setdefault(str(params["label"]), (str(params.get("policy", "")),
                                                  str(params.get("policy_sha256", ""))))
    out: dict[str, Path] = {}
    for label in wanted:
        if label not in targets:
            raise RecordError(shard_dir, None, f"no shard of policy {label!r}: not the folder the campaign wrote")
        text, sha = targets[label]
        ref = policies.parse(text)
        _, now = policies.fingerprint(ref)
        if now != sha:
            raise RecordError(ref.target, None, f"policy {label!r} changed since the campaign ran "
                              f"(sha256 {now[:12]}, ran with {sha[:12]})")
        out.update(_policy_files(label, ref.target))
    return out


def naturalistic(evidence_dir: str | Path, result: NaturalisticCampaign, *, cage_enabled: bool,
                 spec: CageSpec | str | Path | None, command: Sequence[str]) -> Evidence:
    """``EV-naturalistic`` (cages disabled) or ``EV-naturalistic-caged``: one check per
    policy (pass = no collision), the Table 3 metrics of each policy beside the
    paper's; pass iff no policy collided."""
    from cageverify import graph, kernel, rules, sim
    from cageverify.campaign import naturalistic as naturalistic_code
    from cageverify.paper import PAPER_COLUMN_NAMES, TABLE3_METRICS

    out = result.source.parent
    s = resolve_spec(spec)
    check_same_spec(s, result.spec_sha256, result.source)
    rows = result.policies
    if not rows:
        raise RecordError(out, None, "the campaign has no policy: nothing to record")
    for r in rows:
        if r.cage_enabled != cage_enabled:
            raise RecordError(out, None, f"policy {r.label!r} ran with the cages "
                              f"{'enabled' if r.cage_enabled else 'disabled'}, not as recorded")
    heads = [f"{name} [{unit}]" if unit else name for _, name, unit, _ in TABLE3_METRICS]
    table_rows: list[tuple[ev.Figure, ...]] = []
    checks = []
    figures: dict[str, object] = {"policies": len(rows), "episodes": sum(r.episodes for r in rows),
                                  "hours": round(sum(r.hours for r in rows), 3),
                                  "collisions": sum(r.collisions for r in rows),
                                  "traces_audited": sum(r.audit_traces for r in rows),
                                  "traces_clean": sum(r.audit_clean for r in rows)}
    if cage_enabled:
        steps = sum(r.steps for r in rows)
        inter = sum(r.interventions for r in rows)
        figures.update({"interventions": inter, "intervention_rate": round(inter / max(steps, 1), 8)})
    for r in rows:
        n = r.collisions
        checks.append(Check(r.label, Verdict.FAIL if n else Verdict.PASS,
                            f"{n} collisions in {r.episodes} episodes" if n else ""))
        ours = tuple(_round(r.metrics.get(k), nd) for k, _, _, nd in TABLE3_METRICS)
        table_rows.append((r.label, "ours", *ours, r.episodes))
        if r.paper:
            col = PAPER_COLUMN_NAMES.get(r.paper_column or "", str(r.paper_column))
            vals = tuple(_round(r.paper.get(k), nd) for k, _, _, nd in TABLE3_METRICS)
            table_rows.append((r.label, f"paper: {col}", *vals, 120))
        figures[f"{r.label}.min_th_s"] = _round(r.metrics.get("min_th_s"), 4)
        if cage_enabled:
            figures[f"{r.label}.intervention_rate"] = round(r.intervention_rate, 8)
    caged = "enabled" if cage_enabled else "disabled, as in the paper"
    table = Table(f"Table 3 metrics, naturalistic test, cages {caged}: ours beside the paper's",
                  ("policy", "source", *heads, "episodes"), tuple(table_rows))
    about: dict[str, str | Path] = {
        **_campaign_policies(out, [r.label for r in rows]), "spec": spec_file(s),
        "scenarios": package_path("campaigns", "naturalistic.toml"),
        **code_roles(sim, naturalistic_code, kernel, graph, *((rules,) if cage_enabled else ()))}
    return write_record(evidence_dir, id="EV-naturalistic-caged" if cage_enabled else "EV-naturalistic",
                        kind=Kind.EVALUATE_NATURALISTIC, command=command,
                        verdict=Verdict.FAIL if figures["collisions"] else Verdict.PASS,
                        title=f"Naturalistic test, cages {caged}", about=about, figures=figures, checks=checks,
                        tables=[table], artefacts=[out / "table.md", out / "table.csv", out / "table.json",
                                                   *campaign_manifest(out),
                                                   *([out / "headway.png"] if (out / "headway.png").is_file()
                                                     else [])],
                        captions={str(out / "headway.png"): f"Distribution of the time headway over every step of "
                                  f"the naturalistic test, cages {caged}."})


def adversarial(evidence_dir: str | Path, result: AdversarialCampaign, *, command: Sequence[str]) -> Evidence:
    """``EV-adversarial``: one check per policy and lead speed range (pass = no
    adversary made it collide); artefacts adversarial.{json,md} and the figures;
    pass iff no collision."""
    from cageverify import graph, kernel, rules, sim
    from cageverify.campaign import adversarial as adversarial_code
    from cageverify.campaign.results import collisions
    from cageverify.train import a2c

    out = result.source.parent
    rows = result.rows
    if not rows:
        raise RecordError(result.source, None, "no result rows: nothing to record")
    caged = result.cage_enabled
    checks = []
    mins = [r.min_th_s for r in rows if r.min_th_s is not None]
    figures: dict[str, object] = {
        "collisions": collisions(rows), "near_misses": sum(sum(r.near_misses) for r in rows),
        "adversaries": sum(r.adversaries for r in rows), "episodes_per_adversary": rows[0].episodes,
        "cases_saved": sum(r.cases_saved for r in rows), "cases_replayed": sum(r.cases_replayed for r in rows),
        "cage_enabled": caged}
    if mins:
        figures["min_th_s"] = round(min(mins), 4)
    for r in rows:
        n, nm = sum(r.collisions), sum(r.near_misses)
        mth = "-" if r.min_th_s is None else f"{r.min_th_s:.3f} s"
        checks.append(Check(f"{r.label}.{r.speed_range}", Verdict.FAIL if n else Verdict.PASS,
                            f"{n} collisions, {nm} near misses in {r.adversaries} x {r.episodes} "
                            f"episodes; min TH {mth}" if n else ""))
    artefacts: list[str | Path] = [result.source, out / "adversarial.md", *campaign_manifest(out)]
    captions: dict[str, str] = {}
    for name in result.figures:
        p = out / name
        _, group, rng = p.stem.split("_", 2) if p.stem.count("_") >= 2 else ("", p.stem, "")
        artefacts.append(p)
        captions[str(p)] = (f"Adversarial test, {group} models, lead speed range '{rng}': the minimum time "
                            "headway of every adversary training episode (mean and spread over adversaries).")
    about: dict[str, str | Path] = {**_campaign_policies(out, [r.label for r in rows]),
                                    **code_roles(sim, adversarial_code, a2c, kernel, graph)}
    if caged:
        about.update({"spec": spec_file(resolve_spec(result.spec)), **code_roles(rules)})
    return write_record(evidence_dir, id="EV-adversarial", kind=Kind.EVALUATE_ADVERSARIAL, command=command,
                        verdict=Verdict.FAIL if figures["collisions"] else Verdict.PASS,
                        title=f"Adversarial test, cages {'enabled' if caged else 'disabled'}", about=about,
                        figures=figures, checks=checks, artefacts=artefacts, captions=captions)


def ncap(evidence_dir: str | Path, result: NcapCampaign, *, spec: CageSpec | str | Path | None,
         command: Sequence[str]) -> Evidence:
    """``EV-ncap``: per policy a check with the cage on and one with it off (pass = no
    impact), a table of impacts; pass iff no impact with the cage on."""
    from cageverify import graph, kernel, rules, sim
    from cageverify.campaign import ncap as ncap_code

    out = result.source.parent
    s = resolve_spec(spec)
    check_same_spec(s, result.spec_sha256, result.source)
    pols = result.policies
    if not pols:
        raise RecordError(result.source, "policies", "no policy: nothing to record")
    checks = []
    table_rows: list[tuple[ev.Figure, ...]] = []
    totals = {"cage_off": 0, "cage_on": 0}
    cases = 0
    for label, by in pols.items():
        row: list[ev.Figure] = [label, len(by.get("cage_on", by.get("cage_off", ())))]
        cases += int(row[1])
        for key in ("cage_on", "cage_off"):
            hits = [r for r in by.get(key, ()) if r.impact]
            totals[key] += len(hits)
            detail = "; ".join(f"{r.case} at {r.impact_speed_kmh:.1f} km/h" for r in hits)
            checks.append(Check(f"{label}.{key}", Verdict.FAIL if hits else Verdict.PASS,
                                f"{len(hits)} impacts: {detail}" if hits else ""))
        for key in ("cage_off", "cage_on"):
            rs = by.get(key, ())
            row += [sum(r.impact for r in rs),
                    round(max((r.impact_speed_kmh for r in rs if r.impact), default=0.0), 2)]
        table_rows.append(tuple(row))
    table = Table("Euro NCAP AEB Car-to-Car Rear: impacts per policy, cage off and on",
                  ("policy", "cases", "impacts, cage off", "max impact speed off [km/h]", "impacts, cage on",
                   "max impact speed on [km/h]"), tuple(table_rows))
    about: dict[str, str | Path] = {**_campaign_policies(out, list(pols)), "spec": spec_file(s),
                                    "scenarios": package_path("scenarios", "ncap"),
                                    **code_roles(sim, ncap_code, rules, kernel, graph)}
    return write_record(evidence_dir, id="EV-ncap", kind=Kind.EVALUATE_NCAP, command=command,
                        verdict=Verdict.FAIL if totals["cage_on"] else Verdict.PASS,
                        title="Euro NCAP AEB Car-to-Car Rear (CCRs, CCRm, CCRb), cage off and on", about=about,
                        figures={"policies": len(pols), "cases": cases, "impacts_cage_off": totals["cage_off"],
                                 "impacts_cage_on": totals["cage_on"]},
                        checks=checks, tables=[table],
                        artefacts=[result.source, out / "ncap.md", *campaign_manifest(out)])


__all__ = ["adversarial", "naturalistic", "ncap"]
