"""Evidence records of the result-producing commands (one function per command).

Each function turns what a command computed into an :class:`~cageverify.evidence.Evidence`
record with the id and kind the safety case's catalogue expects
(``reports/safety_case.toml``), writes it into the evidence folder
(:func:`cageverify.evidence.write_to`) and returns it. The command line calls one
of them at the end of a command run with ``--evidence DIR``::

    if evidence:
        records.prove(evidence, report, cages, ledger_dir=ledger, command=sys.argv)

Conventions shared by every record:

* the root is the current folder (the checkout): every artefact and every file
  a record is about must lie inside it, or the record is refused with an
  :class:`~cageverify.errors.InputError` naming the path;
* ``command`` is the argv the command ran with (``sys.argv``; its first item is
  stored as ``cageverify`` so that records do not depend on where the tool is
  installed) and ``recheck`` is the same argv, so ``cageverify report recheck``
  re-runs it;
* the verdict is the one the command's exit code gives (0 pass, 1 fail, 3
  inconclusive: what ``report recheck`` compares it with), except where noted;
* ``budgets`` (prove, rss, envelope, repair) are the work budgets the run used and
  ``reproducible`` False when a wall-clock guard cut one of its verdicts short:
  stored as given (``report --strict`` fails on a record that is not reproducible);
* a record is *about* only the files its result depends on (the spec, the
  policy weights, the scenario set, the code that decides it), so an edit
  elsewhere never makes it stale. Code is fingerprinted where the running
  package lies (:func:`package_dir`).
"""

from __future__ import annotations

import math
import numbers
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from cageverify import evidence as ev
from cageverify.errors import InputError
from cageverify.evidence import Check, Evidence, Kind, Table, Verdict
from cageverify.io import load_json, loads_json, read_text

if TYPE_CHECKING:
    from cageverify.analysis.repair import RepairResult
    from cageverify.analysis.rss import RssSweep
    from cageverify.audit import AuditReport
    from cageverify.prover import LedgerCheck, ProofReport
    from cageverify.spec import CageSpec

__all__ = ["RecordError", "adversarial", "audit", "check_ledger", "envelope", "inside_root", "naturalistic",
           "ncap", "normalise_command", "package_dir", "prove", "rss", "train", "write_record"]

#: how a prover verdict reads as a check verdict
_PROVER_VERDICT = {"proved": Verdict.PASS, "refuted": Verdict.FAIL, "unknown": Verdict.INCONCLUSIVE,
                   "error": Verdict.INCONCLUSIVE}

#: the return the paper quotes as the optimum of a 5-minute episode (1 per step at TH = 2 s)
TRAIN_OPTIMUM = 7500.0
#: the moving-average window of "episodes to 95 % of the optimum" (as in cageverify.train.results)
TRAIN_WINDOW = 10


class RecordError(InputError):
    """A record that cannot be made from what the command left (exit code 2)."""


# ------------------------------------------------------------------ shared helpers


def package_dir() -> Path:
    """The folder of the running cageverify package: where its code is fingerprinted."""
    import cageverify

    return Path(cageverify.__file__).resolve().parent


def normalise_command(command: Sequence[str]) -> tuple[str, ...]:
    """The argv as recorded: the program is ``cageverify`` when it is the console
    script or the module (``.../bin/cageverify``, ``python -m cageverify.cli``:
    ``.../cageverify/cli/__main__.py``; ``.../cageverify/cli.py`` before the CLI was a package)."""
    argv = [str(a) for a in command]
    if not argv:
        raise RecordError(None, "command", "empty command line")
    p = Path(argv[0])
    if p.name in ("cageverify", "cageverify.exe") or (
            p.name in ("cli.py", "__main__.py") and p.parent.name == "cageverify") or (
            p.name == "__main__.py" and p.parent.name == "cli" and p.parent.parent.name == "cageverify"):
        argv[0] = "cageverify"
    return tuple(argv)


def _root() -> Path:
    return Path.cwd()


def inside_root(path: str | Path, root: Path, what: str) -> Path:
    """``path`` (relative to the root, or absolute) resolved; a RecordError naming it
    unless it exists inside the root."""
    p = Path(path)
    full = (p if p.is_absolute() else root / p).resolve()
    if not full.is_relative_to(root.resolve()):
        raise RecordError(str(path), what, f"not inside the root {root} (records name files relative to "
                          "the folder the command runs in: run it from the checkout)")
    if not full.exists():
        raise RecordError(str(path), what, "does not exist: cannot fingerprint it")
    return full


def _code(*rels: str) -> dict[str, Path]:
    """``code.<name>`` -> a file or folder of the package (``prover`` -> code.prover,
    ``sim/dynamics.py`` -> code.sim.dynamics)."""
    base = package_dir()
    out: dict[str, Path] = {}
    for rel in rels:
        name = rel.removesuffix(".py").replace("/", ".")
        out[f"code.{name}"] = base / rel
    return out


def _resolve_spec(spec: CageSpec | str | Path | None) -> CageSpec:
    """A spec as :func:`cageverify.spec.resolve` gives it, a bundled name read from
    :func:`package_dir` (where the record fingerprints the package)."""
    from cageverify import spec as specmod

    if not (isinstance(spec, str | Path) or spec is None):
        return spec
    name = specmod.BUNDLED_DEFAULT if spec is None else str(spec)
    if (spec is None or (isinstance(spec, str) and not Path(spec).exists() and "/" not in spec
                         and not spec.endswith(".toml"))):
        bundled = package_dir() / "specs" / f"{name}.toml"
        if bundled.is_file():
            return specmod.load(bundled)
    return specmod.resolve(spec)


def _spec_file(spec: CageSpec) -> Path:
    """The file a spec was loaded from, still holding the bytes that were loaded."""
    p = Path(spec.source)
    if not p.is_file():
        raise RecordError(spec.source, "spec", "the spec file is gone: cannot fingerprint it")
    now = ev.sha256_file(p)
    if now != spec.sha256:
        raise RecordError(spec.source, "spec", f"changed since it was loaded (sha256 {now[:12]}, "
                          f"loaded {spec.sha256[:12]})")
    return p


def _same_spec(spec: CageSpec, recorded_sha: object, source: str | Path) -> None:
    if recorded_sha != spec.sha256:
        raise RecordError(source, "spec", f"the results are about a spec with sha256 {str(recorded_sha)[:12]}, "
                          f"not {spec.name} ({spec.sha256[:12]})")


def evidence_outputs(evidence_dir: str | Path, root: Path) -> list[str]:
    """What evidence runs rewrite, relative to ``root``: the evidence folder and every
    artefact of a record in it. A run of ``make evidence`` rewrites them one command after
    another, so they never make the tree dirty for a later record (records that cannot be
    read are left to the report, which names them)."""
    d = Path(evidence_dir)
    full = (d if d.is_absolute() else root / d).resolve()
    out: list[str] = []
    if full.is_relative_to(root.resolve()):
        out.append(full.relative_to(root.resolve()).as_posix())
    for f in sorted(full.glob("*.json")) if full.is_dir() else []:
        try:
            rec = ev.load(f)
        except InputError:
            continue
        out += [a.path for a in rec.artefacts]
    return out


def write_record(evidence_dir: str | Path, *, id: str, kind: Kind, command: Sequence[str], verdict: Verdict,
                 title: str, about: Mapping[str, str | Path], figures: Mapping[str, object] | None = None,
                 checks: Sequence[Check] = (), tables: Sequence[Table] = (),
                 artefacts: Sequence[str | Path] = (), captions: Mapping[str, str] | None = None,
                 digest_lists: Sequence[str | Path] = (), budgets: Mapping[str, object] | None = None,
                 reproducible: bool = True) -> Evidence:
    """Make a record rooted at the current folder (every path inside it), with
    ``recheck`` = ``command`` (normalised), and write it into ``evidence_dir``.

    ``budgets`` (the work budgets the run used, a JSON object) and ``reproducible``
    (False when a wall-clock guard cut a verdict short) are stored as given; the
    code version ignores :func:`evidence_outputs`."""
    root = _root()
    for a in artefacts:
        inside_root(a, root, "artefacts")
    for role, p in about.items():
        inside_root(p, root, f"about.{role}")
    caps = {str(k): v for k, v in (captions or {}).items()}
    argv = normalise_command(command)
    rec = ev.make(id=id, kind=kind, command=argv, recheck=argv, verdict=verdict, root=root, title=title,
                  figures=figures, checks=checks, tables=tables, artefacts=artefacts, captions=caps,
                  about=about, digest_lists=digest_lists, budgets=budgets, reproducible=reproducible,
                  outputs=evidence_outputs(evidence_dir, root))
    ev.write_to(evidence_dir, rec)
    return rec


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


#: the largest campaign result or metrics file a record is made from [bytes]
MAX_RESULT_BYTES = 256 * 2**20


def _read_json(path: Path, what: str) -> Any:
    """A command's JSON output, read as untrusted input (:func:`cageverify.io.load_json`)."""
    if not os.path.lexists(path):
        raise RecordError(path, None, f"no such file: not a {what}")
    try:
        return load_json(path, max_bytes=MAX_RESULT_BYTES)
    except InputError as e:
        raise RecordError(path, e.field, f"not a readable {what} ({e.problem})") from None


def _manifest(out: Path) -> list[Path]:
    """A campaign's manifest (``campaign.json``: every shard's digest), when it wrote one."""
    return [out / "campaign.json"] if (out / "campaign.json").is_file() else []


# ------------------------------------------------------------------ policies of a campaign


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
        doc = _read_json(f, "campaign shard")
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


# ------------------------------------------------------------------ prove, check-ledger, rss


def prove(evidence_dir: str | Path, report: ProofReport, spec: CageSpec, *,
          ledger_dir: str | Path | None = None, command: Sequence[str],
          budgets: Mapping[str, object] | None = None, reproducible: bool = True) -> Evidence:
    """``EV-prove-<spec>``: one check per obligation (a refutation's detail is its
    counterexample); artefacts the ledger written (when ``ledger_dir``) and the
    spec's drawing ``proofs/<spec>/cages.png`` when there is one."""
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
    root = _root()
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
                        about={"spec": _spec_file(spec), **_code("rules.py", "spec.py", "ops.py", "prover")},
                        figures=figures, checks=checks, artefacts=artefacts, captions=captions, budgets=budgets,
                        reproducible=reproducible)


def check_ledger(evidence_dir: str | Path, checks: Sequence[LedgerCheck], ledger_dir: str | Path, *,
                 command: Sequence[str]) -> Evidence:
    """``EV-check-ledger-<folder>``: one check per re-decided query (pass = its hash
    matches and every solver agrees with the recorded verdict)."""
    d = Path(ledger_dir)
    name = d.resolve().name
    out = [Check(c.id, Verdict.PASS if c.ok else Verdict.FAIL, "; ".join(c.problems)) for c in checks]
    ok = sum(c.ok for c in checks)
    verdict = Verdict.PASS if checks and ok == len(checks) else Verdict.FAIL
    about: dict[str, str | Path] = {"ledger": d / "ledger.json", **_code("prover/__init__.py",
                                                                         "prover/engine.py")}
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
    s = _resolve_spec(spec)
    _same_spec(s, sweep.spec_sha256, s.source)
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
                        about={"spec": _spec_file(s), **_code("analysis/rss.py", "rules.py", "ops.py", "spec.py",
                                                              "prover/engine.py")},
                        figures=figures, checks=checks, budgets=budgets, reproducible=reproducible)


def envelope(evidence_dir: str | Path, result_json_path: str | Path, summary: Mapping[str, Any], *,
             spec: CageSpec | str | Path | None, command: Sequence[str],
             images: Sequence[str | Path] | Mapping[str, str] = (), budgets: Mapping[str, object] | None = None,
             reproducible: bool = True) -> Evidence:
    """``EV-envelope`` from plain data: ``summary`` holds the cell counts ``proved``,
    ``refuted``, ``unknown``, ``error`` (or ``errors``), optionally ``checks`` (a list of
    ``{"name", "verdict", "detail"}``, verdict a prover or a record verdict) and any
    other scalar figures; ``images`` PNG files (or a mapping file -> caption).
    Verdict: fail on a refuted cell, inconclusive on an unknown or an internal error,
    else pass (the prover's convention)."""
    s = _resolve_spec(spec)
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
    return write_record(evidence_dir, id="EV-envelope", kind=Kind.ENVELOPE, command=command,
                        verdict=_verdict_of_counts(n["proved"], n["refuted"], n["unknown"], n["error"]),
                        title=f"Bounded model checking of the caged closed loop ({s.name})",
                        about={"spec": _spec_file(s), **_code("analysis/envelope.py", "analysis/bmc.py",
                                                              "analysis/paving.py", "sim/dynamics.py", "rules.py",
                                                              "ops.py")},
                        figures=figures, checks=checks, artefacts=artefacts, captions=captions, budgets=budgets,
                        reproducible=reproducible)


# ------------------------------------------------------------------ audit, train


def audit(evidence_dir: str | Path, reports: Sequence[AuditReport], *, spec: CageSpec | None,
          command: Sequence[str], digests: str | Path | None = None) -> Evidence:
    """``EV-audit``: one check per audit check (pass = no step of any trace violates
    it), the counts as figures; pass iff every trace is clean.

    The traces are the artefacts, or with ``digests`` a digest list written there
    (:func:`cageverify.evidence.write_digests`: each trace's SHA-256, steps, clean or
    not, violations per check, collisions and interventions) is, for traces too large
    to keep in the repository: the report checks every listed trace that is present,
    and the traces need not be (a campaign regenerates them bit for bit)."""
    from cageverify.audit import CHECKS

    if not reports:
        raise RecordError(None, "traces", "no trace was audited: nothing to record")
    totals = dict.fromkeys(CHECKS, 0)
    for r in reports:
        for k, v in r.counts.items():
            totals[k] = totals.get(k, 0) + int(v)
    checks = []
    for k, total in totals.items():
        bad = [r for r in reports if r.counts.get(k)]
        detail = ""
        if bad:
            first = next((v for r in bad for v in r.violations if v.check == k), None)
            where = f"; first: {bad[0].path} step {first.step} (t = {first.t_s:.2f} s)" if first else ""
            detail = f"{total} steps in {len(bad)} of {len(reports)} traces{where}"
        checks.append(Check(k, Verdict.FAIL if total else Verdict.PASS, detail))
    clean = sum(r.clean for r in reports)
    figures: dict[str, object] = {"traces": len(reports), "clean": clean, "rows": sum(r.rows for r in reports),
                                  "violations": sum(totals.values())}
    figures.update({f"violations.{k}": v for k, v in totals.items()})
    about: dict[str, str | Path] = {**_code("audit.py", "rules.py", "ops.py")}
    if spec is not None:
        about["spec"] = _spec_file(spec)
    root = _root()
    artefacts: list[str | Path] = [r.path for r in reports]
    if digests is not None:
        for r in reports:
            inside_root(r.path, root, "traces")
        details = {r.path: {"rows": r.rows, "clean": r.clean,
                            "violations": {k: int(v) for k, v in sorted(r.counts.items()) if v},
                            "collisions": int(r.summary.get("collisions", 0)),
                            "interventions": int(r.summary.get("interventions", 0))} for r in reports}
        try:
            ev.write_digests(digests, root, [r.path for r in reports], details=details,
                             about=f"the {len(reports)} traces audited by cageverify audit (EV-audit): "
                                   "SHA-256, steps, violations per check")
        except OSError as e:
            raise RecordError(digests, "--digests", f"cannot write: {e.strerror or e}") from None
        artefacts = [digests]
    return write_record(evidence_dir, id="EV-audit", kind=Kind.AUDIT, command=command,
                        verdict=Verdict.PASS if clean == len(reports) else Verdict.FAIL,
                        title=f"Audit of {len(reports)} trace{'s' if len(reports) != 1 else ''} against the cage "
                              "invariants", about=about, figures=figures, checks=checks,
                        artefacts=artefacts, digest_lists=[digests] if digests is not None else ())


def _to95(returns: Sequence[float], window: int = TRAIN_WINDOW) -> int | None:
    """The first episode (1-based) at which the ``window``-episode moving average of the
    return reaches 95 % of the optimum (a full window needed), as cageverify.train.results."""
    for i in range(window - 1, len(returns)):
        if sum(returns[i - window + 1:i + 1]) / window >= 0.95 * TRAIN_OPTIMUM:
            return i + 1
    return None


def train(evidence_dir: str | Path, run_dir: str | Path, cfg_path: str | Path, *,
          command: Sequence[str]) -> Evidence:
    """``EV-train-<config name>``: figures from ``metrics.jsonl`` (episodes, collisions in
    training, episodes and env steps to 95 % of the optimum 7500 when reached);
    artefacts the policy, the metrics and any training curve (png) in the run folder;
    about the config file and the spec. Checks ``optimum_95`` and
    ``no_training_collision``; the verdict is that of ``optimum_95`` (the claim a
    training record supports: the policy learnt the task)."""
    from cageverify.train import config as cfgmod

    run = Path(run_dir)
    cfg = cfgmod.load(cfg_path)
    metrics_path = run / "metrics.jsonl"
    if not os.path.lexists(metrics_path):
        raise RecordError(metrics_path, None, "no such file: not a finished training run")
    try:
        lines = read_text(metrics_path, None, max_bytes=MAX_RESULT_BYTES).splitlines()
        # a diverged loss is logged as NaN: allowed here, the figures below are checked
        rows = [loads_json(line, metrics_path, allow_nan=True) for line in lines if line.strip()]
        returns = [float(r["charts/episode_return"]) for r in rows]
        collisions = sum(bool(r["charts/collision"]) for r in rows)
    except InputError as e:
        raise RecordError(metrics_path, e.field, f"not readable training metrics ({e.problem})") from None
    except (ValueError, KeyError, TypeError) as e:
        raise RecordError(metrics_path, None, f"not readable training metrics ({e})") from None
    if not rows:
        raise RecordError(metrics_path, None, "no episode logged")
    ran = _read_json(run / "config.json", "training run's config") if os.path.lexists(run / "config.json") else {}
    seed = ran.get("seed", cfg.seed) if isinstance(ran, dict) else cfg.seed
    hit = _to95(returns)
    best = max((sum(returns[i - TRAIN_WINDOW + 1:i + 1]) / TRAIN_WINDOW
                for i in range(TRAIN_WINDOW - 1, len(returns))), default=None)
    figures: dict[str, object] = {
        "episodes": len(rows), "collisions_in_training": collisions, "seed": seed,
        "env_steps": int(rows[-1].get("charts/env_steps", 0)),
        "final_return": round(sum(returns[-TRAIN_WINDOW:]) / len(returns[-TRAIN_WINDOW:]), 2),
        "optimum": TRAIN_OPTIMUM, "reached_95pct": hit is not None}
    if hit is not None:
        figures["episodes_to_95pct"] = hit
        figures["env_steps_to_95pct"] = int(rows[hit - 1].get("charts/env_steps", 0))
    checks = [
        Check("optimum_95", Verdict.PASS if hit is not None else Verdict.FAIL,
              f"the {TRAIN_WINDOW}-episode moving average of the return reached {0.95 * TRAIN_OPTIMUM:g} "
              f"at episode {hit}" if hit is not None else
              f"the {TRAIN_WINDOW}-episode moving average of the return never reached "
              f"{0.95 * TRAIN_OPTIMUM:g} in {len(rows)} episodes"
              + (f" (best {best:.0f})" if best is not None else " (fewer episodes than the window)")),
        Check("no_training_collision", Verdict.PASS if not collisions else Verdict.FAIL,
              f"{collisions} of {len(rows)} training episodes ended in a collision" if collisions else ""),
    ]
    artefacts: list[str | Path] = [run / "policy" / "policy.pt", run / "policy" / "policy.json", metrics_path]
    captions: dict[str, str] = {}
    for png in sorted(run.glob("*.png")):
        artefacts.append(png)
        captions[str(png)] = f"Training of {cfg.name} (seed {seed}): {png.stem.replace('_', ' ')}."
    # the results page's curves of every model beside this one (training/curves_*.png for runs/<model>/seed<k>)
    for png in sorted(run.parent.parent.parent.glob("curves_*.png")) if run.parent.parent.name == "runs" else []:
        artefacts.append(png)
        captions[str(png)] = (f"Training curves of the {png.stem.removeprefix('curves_')} models, seeds averaged "
                              "(episode return, moving average).")
    return write_record(evidence_dir, id=f"EV-train-{cfg.name}", kind=Kind.TRAIN, command=command,
                        verdict=checks[0].verdict, title=f"Training {cfg.name} (seed {seed})",
                        about={"config": cfg_path, "spec": _spec_file(_resolve_spec(cfg.spec))},
                        figures=figures, checks=checks, artefacts=artefacts, captions=captions)


# ------------------------------------------------------------------ campaigns


def naturalistic(evidence_dir: str | Path, out_dir: str | Path, rows: Sequence[Mapping[str, Any]], *,
                 cage_enabled: bool, spec: CageSpec | str | Path | None,
                 command: Sequence[str]) -> Evidence:
    """``EV-naturalistic`` (cages disabled) or ``EV-naturalistic-caged``: one check per
    policy (pass = no collision), the Table 3 metrics of each policy beside the
    paper's; pass iff no policy collided."""
    from cageverify.paper import PAPER_COLUMN_NAMES, TABLE3_METRICS

    out = Path(out_dir)
    s = _resolve_spec(spec)
    doc = _read_json(out / "table.json", "naturalistic campaign table")
    _same_spec(s, (doc.get("spec") or {}).get("sha256") if isinstance(doc, dict) else None, out / "table.json")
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
        **_campaign_policies(out, [str(r["label"]) for r in rows]), "spec": _spec_file(s),
        "scenarios": package_dir() / "campaigns" / "naturalistic.toml",
        **_code("sim", "campaign/naturalistic.py", *(("rules.py",) if cage_enabled else ()))}
    return write_record(evidence_dir, id="EV-naturalistic-caged" if cage_enabled else "EV-naturalistic",
                        kind=Kind.EVALUATE_NATURALISTIC, command=command,
                        verdict=Verdict.FAIL if figures["collisions"] else Verdict.PASS,
                        title=f"Naturalistic test, cages {caged}", about=about, figures=figures, checks=checks,
                        tables=[table], artefacts=[out / "table.md", out / "table.csv", out / "table.json",
                                                   *_manifest(out),
                                                   *([out / "headway.png"] if (out / "headway.png").is_file()
                                                     else [])],
                        captions={str(out / "headway.png"): f"Distribution of the time headway over every step of "
                                  f"the naturalistic test, cages {caged}."})


def adversarial(evidence_dir: str | Path, out_dir: str | Path, rows: Sequence[Mapping[str, Any]], *,
                command: Sequence[str]) -> Evidence:
    """``EV-adversarial``: one check per policy and lead speed range (pass = no
    adversary made it collide); artefacts adversarial.{json,md} and the figures;
    pass iff no collision."""
    out = Path(out_dir)
    doc = _read_json(out / "adversarial.json", "adversarial campaign result")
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
    artefacts: list[str | Path] = [out / "adversarial.json", out / "adversarial.md", *_manifest(out)]
    captions: dict[str, str] = {}
    for name in doc.get("figures", []):
        p = out / str(name)
        _, group, rng = p.stem.split("_", 2) if p.stem.count("_") >= 2 else ("", p.stem, "")
        artefacts.append(p)
        captions[str(p)] = (f"Adversarial test, {group} models, lead speed range '{rng}': the minimum time "
                            "headway of every adversary training episode (mean and spread over adversaries).")
    about: dict[str, str | Path] = {**_campaign_policies(out, [str(r["label"]) for r in rows]),
                                    **_code("sim", "campaign/adversarial.py", "train/a2c.py")}
    if caged:
        about.update({"spec": _spec_file(_resolve_spec(config.get("spec"))), **_code("rules.py")})
    return write_record(evidence_dir, id="EV-adversarial", kind=Kind.EVALUATE_ADVERSARIAL, command=command,
                        verdict=Verdict.FAIL if figures["collisions"] else Verdict.PASS,
                        title=f"Adversarial test, cages {'enabled' if caged else 'disabled'}", about=about,
                        figures=figures, checks=checks, artefacts=artefacts, captions=captions)


def ncap(evidence_dir: str | Path, out_dir: str | Path, doc: Mapping[str, Any], *,
         spec: CageSpec | str | Path | None, command: Sequence[str]) -> Evidence:
    """``EV-ncap``: per policy a check with the cage on and one with it off (pass = no
    impact), a table of impacts; pass iff no impact with the cage on."""
    out = Path(out_dir)
    s = _resolve_spec(spec)
    _same_spec(s, (doc.get("spec") or {}).get("sha256"), out / "ncap.json")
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
    about: dict[str, str | Path] = {**_campaign_policies(out, list(pols)), "spec": _spec_file(s),
                                    "scenarios": package_dir() / "scenarios" / "ncap",
                                    **_code("sim", "campaign/ncap.py", "rules.py")}
    return write_record(evidence_dir, id="EV-ncap", kind=Kind.EVALUATE_NCAP, command=command,
                        verdict=Verdict.FAIL if totals["cage_on"] else Verdict.PASS,
                        title="Euro NCAP AEB Car-to-Car Rear (CCRs, CCRm, CCRb), cage off and on", about=about,
                        figures={"policies": len(pols), "cases": cases, "impacts_cage_off": totals["cage_off"],
                                 "impacts_cage_on": totals["cage_on"]},
                        checks=checks, tables=[table],
                        artefacts=[out / "ncap.json", out / "ncap.md", *_manifest(out)])


def repair(evidence_dir: str | Path, result: RepairResult, *, spec: CageSpec, command: Sequence[str],
           budgets: Mapping[str, object] | None = None, reproducible: bool = True) -> Evidence:
    """``EV-repair-<spec name>``: one check per obligation of the repaired spec (pass =
    proved) and, with the RSS option, one per friction value; figures: the extra braking
    per cage. Verdict pass iff the repaired spec is proved in full (and RSS, if asked)."""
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
                        about={"spec": _spec_file(spec), **_code("analysis/repair.py", "rules.py", "spec.py",
                                                                 "prover")},
                        artefacts=[] if result.path is None else [result.path],
                        figures=figures, checks=checks, budgets=budgets, reproducible=reproducible)
