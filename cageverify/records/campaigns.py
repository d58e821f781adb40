"""The records of the test campaigns: naturalistic, adversarial and Euro NCAP, each about
the policies it ran (checked unchanged since), the scenarios and the code."""

from __future__ import annotations

import math
import numbers
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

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


def naturalistic(evidence_dir: str | Path, out_dir: str | Path, rows: Sequence[Mapping[str, Any]], *,
                 cage_enabled: bool, spec: CageSpec | str | Path | None,
                 command: Sequence[str]) -> Evidence:
    """``EV-naturalistic`` (cages disabled) or ``EV-naturalistic-caged``: one check per
    policy (pass = no collision), the Table 3 metrics of each policy beside the
    paper's; pass iff no policy collided."""
    from cageverify import rules, sim
    from cageverify.campaign import naturalistic as naturalistic_code
    from cageverify.paper import PAPER_COLUMN_NAMES, TABLE3_METRICS

    out = Path(out_dir)
    s = resolve_spec(spec)
    doc = read_result_json(out / "table.json", "naturalistic campaign table")
    check_same_spec(s, (doc.get("spec") or {}).get("sha256") if isinstance(doc, dict) else None, out / "table.json")
    if not rows:
        raise RecordError(out, None, "the campaign has no policy: nothing to record")
    for r in rows:
        if bool(r["cage_enabled"]) != cage_enabled:
            raise RecordError(out, None, f"policy {r['label']!r} ran with the cages "
                              f"{'enabled' if r['cage_enabled'] else 'disabled'}, not as recorded")
    heads = [f"{name} [{unit}]" if unit else name for _, name, unit, _ in TABLE3_METRICS]
    table_rows: list[tuple[ev.Figure, ...]] = []
    checks = []
    figures: dict[str, object] = {"policies": len(rows), "episodes": sum(int(r["episodes"]) for r in rows),
                                  "hours": round(sum(float(r["hours"]) for r in rows), 3),
                                  "collisions": sum(int(r["metrics"]["collisions"]) for r in rows),
                                  "traces_audited": sum(int(r["audit"]["traces"]) for r in rows),
                                  "traces_clean": sum(int(r["audit"]["clean"]) for r in rows)}
    if cage_enabled:
        steps = sum(int(r["steps"]) for r in rows)
        inter = sum(int(r["interventions"]) for r in rows)
        figures.update({"interventions": inter, "intervention_rate": round(inter / max(steps, 1), 8)})
    for r in rows:
        label, m = str(r["label"]), r["metrics"]
        n = int(m["collisions"])
        checks.append(Check(label, Verdict.FAIL if n else Verdict.PASS,
                            f"{n} collisions in {r['episodes']} episodes" if n else ""))
        ours = tuple(_round(m[k], nd) for k, _, _, nd in TABLE3_METRICS)
        table_rows.append((label, "ours", *ours, int(r["episodes"])))
        paper = r.get("paper")
        if paper:
            col = PAPER_COLUMN_NAMES.get(str(r.get("paper_column") or ""), str(r.get("paper_column")))
            vals = tuple(_round(paper[k], nd) for k, _, _, nd in TABLE3_METRICS)
            table_rows.append((label, f"paper: {col}", *vals, 120))
        figures[f"{label}.min_th_s"] = _round(m["min_th_s"], 4)
        if cage_enabled:
            figures[f"{label}.intervention_rate"] = round(float(r["intervention_rate"]), 8)
    caged = "enabled" if cage_enabled else "disabled, as in the paper"
    table = Table(f"Table 3 metrics, naturalistic test, cages {caged}: ours beside the paper's",
                  ("policy", "source", *heads, "episodes"), tuple(table_rows))
    about: dict[str, str | Path] = {
        **_campaign_policies(out, [str(r["label"]) for r in rows]), "spec": spec_file(s),
        "scenarios": package_path("campaigns", "naturalistic.toml"),
        **code_roles(sim, naturalistic_code, *((rules,) if cage_enabled else ()))}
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


def adversarial(evidence_dir: str | Path, out_dir: str | Path, rows: Sequence[Mapping[str, Any]], *,
                command: Sequence[str]) -> Evidence:
    """``EV-adversarial``: one check per policy and lead speed range (pass = no
    adversary made it collide); artefacts adversarial.{json,md} and the figures;
    pass iff no collision."""
    from cageverify import rules, sim
    from cageverify.campaign import adversarial as adversarial_code
    from cageverify.train import a2c

    out = Path(out_dir)
    doc = read_result_json(out / "adversarial.json", "adversarial campaign result")
    if not isinstance(doc, dict) or not rows:
        raise RecordError(out / "adversarial.json", None, "no result rows: nothing to record")
    config = doc.get("config") or {}
    caged = bool(config.get("cage_enabled", False))
    checks = []
    mins = [float(r["min_th_s"]) for r in rows if r.get("min_th_s") is not None]
    cases = [c for r in rows for c in r.get("cases", [])]
    figures: dict[str, object] = {
        "collisions": sum(sum(r["collisions"]) for r in rows),
        "near_misses": sum(sum(r["near_misses"]) for r in rows),
        "adversaries": sum(int(r["adversaries"]) for r in rows), "episodes_per_adversary": int(rows[0]["episodes"]),
        "cases_saved": len(cases), "cases_replayed": sum(bool(c.get("replayed")) for c in cases),
        "cage_enabled": caged}
    if mins:
        figures["min_th_s"] = round(min(mins), 4)
    for r in rows:
        n, nm = sum(r["collisions"]), sum(r["near_misses"])
        mth = "-" if r.get("min_th_s") is None else f"{float(r['min_th_s']):.3f} s"
        checks.append(Check(f"{r['label']}.{r['speed_range']}", Verdict.FAIL if n else Verdict.PASS,
                            f"{n} collisions, {nm} near misses in {r['adversaries']} x {r['episodes']} "
                            f"episodes; min TH {mth}" if n else ""))
    artefacts: list[str | Path] = [out / "adversarial.json", out / "adversarial.md", *campaign_manifest(out)]
    captions: dict[str, str] = {}
    for name in doc.get("figures", []):
        p = out / str(name)
        _, group, rng = p.stem.split("_", 2) if p.stem.count("_") >= 2 else ("", p.stem, "")
        artefacts.append(p)
        captions[str(p)] = (f"Adversarial test, {group} models, lead speed range '{rng}': the minimum time "
                            "headway of every adversary training episode (mean and spread over adversaries).")
    about: dict[str, str | Path] = {**_campaign_policies(out, [str(r["label"]) for r in rows]),
                                    **code_roles(sim, adversarial_code, a2c)}
    if caged:
        about.update({"spec": spec_file(resolve_spec(config.get("spec"))), **code_roles(rules)})
    return write_record(evidence_dir, id="EV-adversarial", kind=Kind.EVALUATE_ADVERSARIAL, command=command,
                        verdict=Verdict.FAIL if figures["collisions"] else Verdict.PASS,
                        title=f"Adversarial test, cages {'enabled' if caged else 'disabled'}", about=about,
                        figures=figures, checks=checks, artefacts=artefacts, captions=captions)


def ncap(evidence_dir: str | Path, out_dir: str | Path, doc: Mapping[str, Any], *,
         spec: CageSpec | str | Path | None, command: Sequence[str]) -> Evidence:
    """``EV-ncap``: per policy a check with the cage on and one with it off (pass = no
    impact), a table of impacts; pass iff no impact with the cage on."""
    from cageverify import rules, sim
    from cageverify.campaign import ncap as ncap_code

    out = Path(out_dir)
    s = resolve_spec(spec)
    check_same_spec(s, (doc.get("spec") or {}).get("sha256"), out / "ncap.json")
    pols: Mapping[str, Mapping[str, Sequence[Mapping[str, Any]]]] = doc.get("policies") or {}
    if not pols:
        raise RecordError(out / "ncap.json", "policies", "no policy: nothing to record")
    checks = []
    table_rows: list[tuple[ev.Figure, ...]] = []
    totals = {"cage_off": 0, "cage_on": 0}
    cases = 0
    for label, by in pols.items():
        row: list[ev.Figure] = [label, len(by.get("cage_on", by.get("cage_off", [])))]
        cases += int(row[1])
        for key in ("cage_on", "cage_off"):
            hits = [r for r in by.get(key, []) if r["impact"]]
            totals[key] += len(hits)
            detail = "; ".join(f"{r['case']} at {float(r['impact_speed_kmh']):.1f} km/h" for r in hits)
            checks.append(Check(f"{label}.{key}", Verdict.FAIL if hits else Verdict.PASS,
                                f"{len(hits)} impacts: {detail}" if hits else ""))
        for key in ("cage_off", "cage_on"):
            rs = list(by.get(key, []))
            row += [sum(bool(r["impact"]) for r in rs),
                    round(max((float(r["impact_speed_kmh"]) for r in rs if r["impact"]), default=0.0), 2)]
        table_rows.append(tuple(row))
    table = Table("Euro NCAP AEB Car-to-Car Rear: impacts per policy, cage off and on",
                  ("policy", "cases", "impacts, cage off", "max impact speed off [km/h]", "impacts, cage on",
                   "max impact speed on [km/h]"), tuple(table_rows))
    about: dict[str, str | Path] = {**_campaign_policies(out, list(pols)), "spec": spec_file(s),
                                    "scenarios": package_path("scenarios", "ncap"),
                                    **code_roles(sim, ncap_code, rules)}
    return write_record(evidence_dir, id="EV-ncap", kind=Kind.EVALUATE_NCAP, command=command,
                        verdict=Verdict.FAIL if totals["cage_on"] else Verdict.PASS,
                        title="Euro NCAP AEB Car-to-Car Rear (CCRs, CCRm, CCRb), cage off and on", about=about,
                        figures={"policies": len(pols), "cases": cases, "impacts_cage_off": totals["cage_off"],
                                 "impacts_cage_on": totals["cage_on"]},
                        checks=checks, tables=[table],
                        artefacts=[out / "ncap.json", out / "ncap.md", *campaign_manifest(out)])


__all__ = ["adversarial", "naturalistic", "ncap"]
