"""The adversarial campaign: adversaries per follower and speed range run as shards, their
findings replayed, summarised and plotted (the paper's Figures 7-10) as one output set."""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cageverify.campaign.adversarial.adversary import (
    SPEED_RANGES,
    AdversaryConfig,
    AdversaryConfigError,
    lead_speed_range,
)
from cageverify.campaign.adversarial.cases import replay_case
from cageverify.campaign.adversarial.run import adversary_run
from cageverify.errors import InternalError
from cageverify.io import atomic_write_text
from cageverify.sim.rollout import policy_fingerprint


def plot_adversarial(results: Mapping[str, Sequence[Mapping[str, Any]]], out_path: str | Path, title: str, *,
                     smooth: int = 1) -> Path:
    """The paper's Figures 7-10: min TH per adversary training episode, mean over runs with a +-1 std band.

    ``results``: model label -> its adversary run results (:func:`run_adversary`),
    typically 3 per model, all of one speed range. One line per model;
    ``smooth`` > 1 draws a moving average of that many episodes.
    """
    import matplotlib

    from cageverify.plot import save_figure
    from cageverify.train.plots import moving_average

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not results:
        raise AdversaryConfigError(None, "results", "nothing to plot")
    fig, ax = plt.subplots(figsize=(7.2, 4.2))
    for j, (label, runs) in enumerate(results.items()):
        if not runs:
            raise AdversaryConfigError(None, f"results[{label!r}]", "no runs")
        curves = [np.array([np.nan if x is None else float(x) for x in r["min_th_s"]]) for r in runs]
        n = min(c.size for c in curves)
        stack = np.stack([c[:n] for c in curves])
        mean, std = np.nanmean(stack, axis=0), np.nanstd(stack, axis=0)
        if smooth > 1:
            mean, std = moving_average(mean, smooth), moving_average(std, smooth)
        x = np.arange(n)
        color = f"C{j}"
        ax.plot(x, mean, color=color, lw=1.6, label=f"{label} ({len(runs)} run{'s' if len(runs) > 1 else ''})")
        ax.fill_between(x, mean - std, mean + std, color=color, alpha=0.2, lw=0)
    ax.set_xlabel("adversary training episode")
    ax.set_ylabel("minimum TH in the episode [s]")
    ax.set_ylim(bottom=0)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return save_figure(fig, out_path)


# ---------------------------------------------------------------- as a campaign

TASK = "cageverify.campaign.adversarial:run_shard"


def run_shard(params: dict[str, Any], work: Path) -> dict[str, Any]:
    """The shard task: one adversary against one follower in one speed range."""
    from cageverify.campaign.policies import load, parse

    ref = parse(params["policy"])
    policy = load(ref)
    fp = policy_fingerprint(policy)
    if fp[1] != params["policy_sha256"]:
        raise AdversaryConfigError(params["policy"], None, "the policy changed since the campaign was planned")
    res = adversary_run(policy, policy_ref=ref.text, fingerprint=fp, speed_range=params["speed_range"],
                        seed=int(params["seed"]), episodes=int(params["episodes"]), out_dir=work,
                        config=params["config"])
    res["label"] = params["label"]
    for c in res["cases"]:  # every saved finding must replay exactly, or it is no finding (InternalError)
        rep = replay_case(work / c["path"], check_policy=False)
        c["replayed"] = bool(rep.collided) == (c["kind"] == "collision")
        if not c["replayed"]:
            raise InternalError(f"saved case {c['path']} replayed without its outcome")
    return res


def _groups(labels: Sequence[str]) -> dict[str, list[str]]:
    """The paper's figure groups: deep models (Figures 7, 8) and shallow ones (9, 10); others apart."""
    out: dict[str, list[str]] = {}
    for lab in labels:
        base = lab.split("/")[0]
        out.setdefault("shallow" if base.startswith("shallow") else "deep", []).append(lab)
    return out


def summarise(results: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Per (policy, speed range): collisions, near misses, the min TH reached, and the
    mean min TH over the first and the last tenth of the adversaries' episodes."""
    by: dict[tuple[str, str], list[Mapping[str, Any]]] = {}
    for r in results:
        by.setdefault((r["label"], r["speed_range"]), []).append(r)
    rows = []
    for (label, rng), runs in by.items():
        th = np.array([[np.nan if x is None else float(x) for x in r["min_th_s"]] for r in runs])
        k = max(1, th.shape[1] // 10)
        rows.append({
            "label": label, "speed_range": rng, "v_lead_range_mps": runs[0]["v_lead_range_mps"],
            "adversaries": len(runs), "episodes": int(th.shape[1]),
            "collisions": [int(r["collisions"]) for r in runs], "near_misses": [int(r["near_misses"]) for r in runs],
            "first_collision_episode": [r["first_collision_episode"] for r in runs],
            "min_th_s": float(np.nanmin(th)) if np.isfinite(th).any() else None,
            "first_tenth_mean_min_th_s": float(np.nanmean(th[:, :k])),
            "last_tenth_mean_min_th_s": float(np.nanmean(th[:, -k:])),
            "last_tenth_std_min_th_s": float(np.nanstd(np.nanmean(th[:, -k:], axis=1))),
            "cases": [{"run": r["seed"], **c} for r in runs for c in r["cases"]],
        })
    return rows


def render_markdown(rows: Sequence[Mapping[str, Any]]) -> str:
    lines = ["| policy | lead speed [m/s] | adversaries x episodes | collisions (per adversary) | near misses "
             "(min TH < 0.5 s) | min TH reached [s] | mean min TH, first / last tenth of episodes [s] |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        lo, hi = r["v_lead_range_mps"]
        mth = "-" if r["min_th_s"] is None else f"{r['min_th_s']:.3f}"
        lines.append(f"| {r['label']} | [{lo:g}, {hi:g}] | {r['adversaries']} x {r['episodes']} | "
                     f"{sum(r['collisions'])} ({', '.join(map(str, r['collisions']))}) | "
                     f"{sum(r['near_misses'])} ({', '.join(map(str, r['near_misses']))}) | {mth} | "
                     f"{r['first_tenth_mean_min_th_s']:.3f} / {r['last_tenth_mean_min_th_s']:.3f} |")
    return "\n".join(lines) + "\n"


def evaluate(refs: Sequence[Any], out_dir: Path, *, speed_ranges: Sequence[str] = ("training", "low"),
             adversaries: int = 3, episodes: int = 2500, config: Mapping[str, Any] | None = None,
             backend: str = "local", jobs: int = 1, address: str | None = None, fresh: bool = False,
             progress: Callable[[int, int, str], None] | None = None) -> list[dict[str, Any]]:
    """``adversaries`` adversaries per policy and speed range (one shard each, seeds 0..n-1);
    writes adversarial.{md,json} and the figures ``adversarial_<group>_<range>.png``, as one set."""
    from cageverify.campaign import policies, shards

    cfg = AdversaryConfig.from_json(dict(config or {}))  # validate before planning
    for r in speed_ranges:
        lead_speed_range(r)
    if adversaries < 1 or episodes < 1:
        raise AdversaryConfigError(None, "adversaries" if adversaries < 1 else "episodes", "must be at least 1")
    plan = []
    for ref in refs:
        _, sha = policies.fingerprint(ref)
        safe = shards.key_part(ref.label)
        for rng in speed_ranges:
            for s in range(adversaries):
                plan.append(shards.Shard(key=f"adv.{safe}.{rng}.{s}", task=TASK, params={
                    "policy": ref.text, "label": ref.label, "policy_sha256": sha, "speed_range": rng, "seed": s,
                    "episodes": episodes, "config": cfg.to_json()}))
    results = shards.run(plan, out_dir, backend=backend, jobs=jobs, address=address, fresh=fresh,
                         meta={"campaign": "adversarial"}, progress=progress,
                         summary=("adversarial.md", "adversarial.json", "adversarial_*.png"))
    for shard, res in zip(plan, results, strict=True):  # saved cases, relative to the campaign folder
        for c in res["cases"]:
            c["path"] = f"{shard.key}/{c['path']}"
    rows = summarise(results)
    figures = []
    with shards.summary_set(out_dir) as pending:
        for rng in speed_ranges:
            for group, labels in _groups([r.label for r in refs]).items():
                runs = {lab: [r for r in results if r["label"] == lab and r["speed_range"] == rng]
                        for lab in labels}
                lo, hi = SPEED_RANGES[rng]
                path = pending / f"adversarial_{group}_{rng}.png"
                plot_adversarial(runs, path, f"{group} models, lead speed in [{lo:g}, {hi:g}] m/s, "
                                 f"{adversaries} adversaries each", smooth=max(1, episodes // 50))
                figures.append(path.name)
        doc = {"campaign": "adversarial", "config": cfg.to_json(), "episodes": episodes,
               "adversaries": adversaries, "rows": rows, "figures": figures}
        atomic_write_text(pending / "adversarial.md", render_markdown(rows))
        atomic_write_text(pending / "adversarial.json", json.dumps(doc, indent=2) + "\n")
    return rows


__all__ = ["TASK", "evaluate", "plot_adversarial", "render_markdown", "run_shard", "summarise"]
