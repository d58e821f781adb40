"""The records of the proof commands: prove, check-ledger, rss, envelope and repair."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from cageverify.evidence import Check, Evidence, Kind, Verdict
from cageverify.records.common import (
    RecordError,
    check_same_spec,
    code_roles,
    resolve_spec,
    root_folder,
    spec_file,
    write_record,
)

if TYPE_CHECKING:
    from cageverify.analysis.repair import RepairResult
    from cageverify.analysis.rss import RssSweep
    from cageverify.prover import LedgerCheck, ProofReport
    from cageverify.spec import CageSpec

#: how a prover verdict reads as a check verdict
_PROVER_VERDICT = {"proved": Verdict.PASS, "refuted": Verdict.FAIL, "unknown": Verdict.INCONCLUSIVE,
                   "error": Verdict.INCONCLUSIVE}


def _verdict_of_counts(proved: int, refuted: int, unknown: int, error: int) -> Verdict:
    """The prover's exit-code convention: an internal error or an unknown makes a run
    inconclusive unless something is refuted (and nothing errs); a refutation fails it."""
    if error or unknown:
        return Verdict.FAIL if refuted and not error else Verdict.INCONCLUSIVE
    return Verdict.FAIL if refuted else Verdict.PASS


def _cex_text(cex: Mapping[str, Any] | None) -> str:
    from cageverify.prover.engine import format_value

    if not cex:
        return ""
    return ", ".join(f"{k}={format_value(v)}" for k, v in cex.items())


def _detail(cex: Mapping[str, Any] | None, reason: str | None) -> str:
    text = _cex_text(cex)
    if reason:
        text = f"{text} ({reason})" if text else reason
    return text


def prove(evidence_dir: str | Path, report: ProofReport, spec: CageSpec, *,
          ledger_dir: str | Path | None = None, command: Sequence[str],
          budgets: Mapping[str, object] | None = None, reproducible: bool = True) -> Evidence:
    """``EV-prove-<spec>``: one check per obligation (a refutation's detail is its
    counterexample); artefacts the ledger written (when ``ledger_dir``) and the
    spec's drawing ``proofs/<spec>/cages.png`` when there is one."""
    from cageverify import ops, prover, rules
    from cageverify import spec as spec_code

    if report.spec_sha256 != spec.sha256:
        raise RecordError(spec.source, "spec", "the proof report is about another spec "
                          f"(sha256 {report.spec_sha256[:12]}, not {spec.sha256[:12]})")
    checks = [Check(r.id, _PROVER_VERDICT[r.verdict.value], _detail(r.counterexample, r.reason)
                    if r.verdict.value != "proved" else "") for r in report.results]
    c = report.counts()
    figures: dict[str, object] = {"obligations": len(report.results), "proved": c["proved"],
                                  "refuted": c["refuted"], "unknown": c["unknown"], "errors": c["error"],
                                  "seconds": round(sum(r.seconds for r in report.results), 3)}
    artefacts: list[str | Path] = []
    captions: dict[str, str] = {}
    if ledger_dir is not None:
        d = Path(ledger_dir)
        artefacts.append(d / "ledger.json")
        artefacts += [d / "smtlib" / f"{r.id}.smt2" for r in report.results]
    root = root_folder()
    for png in dict.fromkeys([root / "proofs" / spec.name / "cages.png",
                              *([Path(ledger_dir) / "cages.png"] if ledger_dir is not None else [])]):
        full = png if png.is_absolute() else root / png
        if full.is_file() and full.resolve() not in {(root / a).resolve() for a in artefacts}:
            artefacts.append(png)
            captions[str(png)] = (f"The {spec.name} cages: brake demand against each cage's metric, "
                                  "with the jumps the prover found (cageverify plot).")
    return write_record(evidence_dir, id=f"EV-prove-{spec.name}", kind=Kind.PROVE, command=command,
                        verdict=Verdict.from_exit_code(report.exit_code),
                        title=f"z3 verdicts of the obligations of {spec.name}",
                        about={"spec": spec_file(spec), **code_roles(rules, spec_code, ops, prover)},
                        figures=figures, checks=checks, artefacts=artefacts, captions=captions, budgets=budgets,
                        reproducible=reproducible)


def check_ledger(evidence_dir: str | Path, checks: Sequence[LedgerCheck], ledger_dir: str | Path, *,
                 command: Sequence[str]) -> Evidence:
    """``EV-check-ledger-<folder>``: one check per re-decided query (pass = its hash
    matches and every solver agrees with the recorded verdict)."""
    from cageverify import prover
    from cageverify.prover import engine, ledger

    d = Path(ledger_dir)
    name = d.resolve().name
    out = [Check(c.id, Verdict.PASS if c.ok else Verdict.FAIL, "; ".join(c.problems)) for c in checks]
    ok = sum(c.ok for c in checks)
    verdict = Verdict.PASS if checks and ok == len(checks) else Verdict.FAIL
    about: dict[str, str | Path] = {"ledger": d / "ledger.json", **code_roles(ledger, engine, init_of=[prover])}
    if (d / "smtlib").is_dir():
        about["smtlib"] = d / "smtlib"
    return write_record(evidence_dir, id=f"EV-check-ledger-{name}", kind=Kind.CHECK_LEDGER, command=command,
                        verdict=verdict, title=f"The ledger {name} re-decided by z3 and cvc5 from its SMT-LIB text",
                        about=about, figures={"queries": len(checks), "agreed": ok, "disagreed": len(checks) - ok},
                        checks=out)


def rss(evidence_dir: str | Path, sweep: RssSweep, *, spec: CageSpec | str | Path | None,
        command: Sequence[str], budgets: Mapping[str, object] | None = None, reproducible: bool = True) -> Evidence:
    """``EV-rss``: one check per friction value (a refutation's detail is the state
    closer than RSS's safe distance where the cage does not brake)."""
    from cageverify import ops, rules
    from cageverify import spec as spec_code
    from cageverify.analysis import rss as rss_code
    from cageverify.prover import engine

    s = resolve_spec(spec)
    check_same_spec(s, sweep.spec_sha256, s.source)
    checks = []
    figures: dict[str, object] = {"frictions": len(sweep.checks), "seconds": round(sweep.seconds, 3)}
    counts = {v: 0 for v in _PROVER_VERDICT}
    for c in sweep.checks:
        name = f"mu={float(c.friction):g}"
        v = c.verdict.value
        counts[v] += 1
        checks.append(Check(name, _PROVER_VERDICT[v], _detail(c.counterexample, c.result.reason)
                            if v != "proved" else ""))
        if c.required_time_headway_s is not None:
            figures[f"{name}.required_th_s"] = round(float(c.required_time_headway_s), 6)
    figures.update({"proved": counts["proved"], "refuted": counts["refuted"], "unknown": counts["unknown"],
                    "errors": counts["error"]})
    return write_record(evidence_dir, id="EV-rss", kind=Kind.RSS, command=command,
                        verdict=Verdict.from_exit_code(sweep.exit_code),
                        title=f"The {s.name} cages against RSS's minimum safe longitudinal distance",
                        about={"spec": spec_file(s), **code_roles(rss_code, rules, ops, spec_code, engine)},
                        figures=figures, checks=checks, budgets=budgets, reproducible=reproducible)


def envelope(evidence_dir: str | Path, result_json_path: str | Path, summary: Mapping[str, Any], *,
             spec: CageSpec | str | Path | None, command: Sequence[str],
             images: Sequence[str | Path] | Mapping[str, str] = (), budgets: Mapping[str, object] | None = None,
             reproducible: bool = True, policy: Mapping[str, str] | None = None, cage: bool = True) -> Evidence:
    """``EV-envelope`` from plain data (with a learned ``policy`` in the loop, its identity
    ``{"path", "class", "sha256"}``: ``EV-envelope-<model>-<seed>-caged`` or ``-uncaged``,
    citing the policy's weights too): ``summary`` holds the cell counts ``proved``,
    ``refuted``, ``unknown``, ``error`` (or ``errors``), optionally ``checks`` (a list of
    ``{"name", "verdict", "detail"}``, verdict a prover or a record verdict) and any
    other scalar figures; ``images`` PNG files (or a mapping file -> caption).
    Verdict: fail on a refuted cell, inconclusive on an unknown or an internal error,
    else pass (the prover's convention)."""
    from cageverify import graph, kernel, ops, rules
    from cageverify.analysis import (
        bmc,
        certify,
        enclosure,
        interval,
        paving,
        query,
        reach,
        step_graph,
        z3work,
    )
    from cageverify.analysis import envelope as envelope_code
    from cageverify.sim import dynamics

    s = resolve_spec(spec)
    n: dict[str, int] = {}
    for key, aliases in (("proved", ()), ("refuted", ()), ("unknown", ()), ("error", ("errors",))):
        raw = next((summary[k] for k in (key, *aliases) if k in summary), 0)
        if isinstance(raw, bool) or not isinstance(raw, int) or raw < 0:
            raise RecordError(result_json_path, f"summary.{key}", f"must be a count, not {raw!r}")
        n[key] = raw
    figures: dict[str, object] = {k: v for k, v in summary.items() if k not in ("checks", "error", "errors")
                                  and isinstance(v, str | int | float | bool)}
    figures.update({"proved": n["proved"], "refuted": n["refuted"], "unknown": n["unknown"],
                    "errors": n["error"], "cells": sum(n.values())})
    checks = []
    for i, c in enumerate(summary.get("checks") or ()):
        if not isinstance(c, Mapping) or not isinstance(c.get("name"), str):
            raise RecordError(result_json_path, f"summary.checks[{i}]", "must be an object with a name")
        raw_v = str(c.get("verdict", ""))
        try:
            v = _PROVER_VERDICT[raw_v] if raw_v in _PROVER_VERDICT else Verdict(raw_v)
        except ValueError:
            raise RecordError(result_json_path, f"summary.checks[{i}].verdict",
                              f"{raw_v!r} is not proved, refuted, unknown, error, pass, fail or inconclusive") from None
        checks.append(Check(c["name"], v, str(c.get("detail", ""))))
    captions = dict(images) if isinstance(images, Mapping) else {}
    artefacts: list[str | Path] = [result_json_path, *(images.keys() if isinstance(images, Mapping) else images)]
    # the rest of what the run wrote beside the result: the replayable counterexamples, the standstill query
    folder = Path(result_json_path).parent
    artefacts += [folder / name for name in ("standstill.json", "counterexamples", "standstill")
                  if (folder / name).exists()]
    about: dict[str, Path] = {"spec": spec_file(s)}
    rid, title = "EV-envelope", f"Bounded model checking of the caged closed loop ({s.name})"
    if policy is not None:
        from cageverify.campaign.policies import parse as parse_policy_ref

        folder_p = Path(policy["path"])
        weights = folder_p / "policy.json" if folder_p.is_dir() else folder_p
        label = parse_policy_ref(policy["path"]).label  # training/runs/<model>/seed<k>/policy -> <model>/seed<k>
        safe = "".join(ch if ch.isalnum() or ch == "-" else "-" for ch in label)
        rid = f"EV-envelope-{safe}-{'caged' if cage else 'uncaged'}"
        title = (f"Bounded model checking of the closed loop with {label} driving, the {s.name} cage "
                 + ("on" if cage else "off"))
        about["policy"] = weights
    elif not cage:
        raise RecordError(result_json_path, "cage", "an envelope without the cage needs a policy in the loop")
    return write_record(evidence_dir, id=rid, kind=Kind.ENVELOPE, command=command,
                        verdict=_verdict_of_counts(n["proved"], n["refuted"], n["unknown"], n["error"]),
                        title=title,
                        about={**about, **code_roles(envelope_code, bmc, paving, reach, query,
                                                                   step_graph, interval, enclosure, certify, z3work,
                                                                   dynamics, rules, ops, graph, kernel)},
                        figures=figures, checks=checks, artefacts=artefacts, captions=captions, budgets=budgets,
                        reproducible=reproducible)


def repair(evidence_dir: str | Path, result: RepairResult, *, spec: CageSpec, command: Sequence[str],
           budgets: Mapping[str, object] | None = None, reproducible: bool = True) -> Evidence:
    """``EV-repair-<spec name>``: one check per obligation of the repaired spec (pass =
    proved) and, with the RSS option, one per friction value; figures: the extra braking
    per cage. Verdict pass iff the repaired spec is proved in full (and RSS, if asked)."""
    from cageverify import prover, rules
    from cageverify import spec as spec_code
    from cageverify.analysis import repair as repair_code

    checks = []
    if result.proof is not None:
        checks += [Check(r.id, _PROVER_VERDICT[r.verdict.value], _detail(r.counterexample, r.reason)
                         if r.verdict.value != "proved" else "") for r in result.proof.results]
    checks += [Check(f"rss.mu={float(c.friction):g}", _PROVER_VERDICT[c.verdict.value],
                     _detail(c.counterexample, c.result.reason) if c.verdict.value != "proved" else "")
               for c in result.rss_checks]
    figures: dict[str, object] = {"knot_step_s": float(result.knot_step), "seconds": round(result.seconds, 3)}
    for c in result.cages:
        figures[f"{c.name}.max_extra_brake"] = float(c.max_extra)
        figures[f"{c.name}.integrated_extra_brake_s"] = float(c.extra_integral)
        figures[f"{c.name}.changed"] = c.changed
    ok = result.proved_in_full and all(c.verdict.value == "proved" for c in result.rss_checks)
    return write_record(evidence_dir, id=f"EV-repair-{spec.name}", kind=Kind.REPAIR, command=command,
                        verdict=Verdict.PASS if ok else Verdict.FAIL,
                        title=f"The least intrusive continuous, monotone cage above {spec.name}",
                        about={"spec": spec_file(spec), **code_roles(repair_code, rules, spec_code, prover)},
                        artefacts=[] if result.path is None else [result.path],
                        figures=figures, checks=checks, budgets=budgets, reproducible=reproducible)


__all__ = ["check_ledger", "envelope", "prove", "repair", "rss"]
