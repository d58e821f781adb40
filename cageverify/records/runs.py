"""The records of an audit of traces and of a training run."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from cageverify import evidence as ev
from cageverify.errors import InputError
from cageverify.evidence import Check, Evidence, Kind, Verdict
from cageverify.io import loads_json, read_text
from cageverify.records.common import (
    MAX_RESULT_BYTES,
    RecordError,
    code_roles,
    inside_root,
    read_result_json,
    resolve_spec,
    root_folder,
    spec_file,
    write_record,
)

if TYPE_CHECKING:
    from cageverify.audit import AuditReport
    from cageverify.spec import CageSpec

#: the return the paper quotes as the optimum of a 5-minute episode (1 per step at TH = 2 s)
TRAIN_OPTIMUM = 7500.0
#: the moving-average window of "episodes to 95 % of the optimum" (as in cageverify.train.results)
TRAIN_WINDOW = 10


def audit(evidence_dir: str | Path, reports: Sequence[AuditReport], *, spec: CageSpec | None,
          command: Sequence[str], digests: str | Path | None = None) -> Evidence:
    """``EV-audit``: one check per audit check (pass = no step of any trace violates
    it), the counts as figures; pass iff every trace is clean.

    The traces are the artefacts, or with ``digests`` a digest list written there
    (:func:`cageverify.evidence.write_digests`: each trace's SHA-256, steps, clean or
    not, violations per check, collisions and interventions) is, for traces too large
    to keep in the repository: the report checks every listed trace that is present,
    and the traces need not be (a campaign regenerates them bit for bit)."""
    from cageverify import audit as audit_code
    from cageverify import ops, rules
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
    about: dict[str, str | Path] = {**code_roles(audit_code, rules, ops)}
    if spec is not None:
        about["spec"] = spec_file(spec)
    root = root_folder()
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
    ran = read_result_json(run / "config.json", "training run's config") if os.path.lexists(run / "config.json") else {}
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
                        about={"config": cfg_path, "spec": spec_file(resolve_spec(cfg.spec))},
                        figures=figures, checks=checks, artefacts=artefacts, captions=captions)


__all__ = ["TRAIN_OPTIMUM", "TRAIN_WINDOW", "audit", "train"]
