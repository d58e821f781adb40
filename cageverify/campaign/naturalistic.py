"""The naturalistic test: the paper's 120 five-minute scenarios, any policy, Table 3.

The scenario set is fixed and shipped (``cageverify/campaigns/naturalistic.toml``):
120 episode seeds, each with the start it fixes (friction, gap, speeds) and a
SHA-256 of its whole lead-acceleration sequence, so that a change in the
simulator that would silently change the test is caught
(:func:`verify_set`). The lead behaves as in training (PAPER.md): speeds in
[17, 40] m/s, accelerations in [-2, 2] m/s^2, emergency braking at
[-6, -3] m/s^2 about once an hour; friction in [0.4, 1.0] per episode.

As in the paper the cages are **disabled** at test (``cage_enabled=False``);
with them enabled the table also reports how often they intervened.

Each shard drives one policy through a slice of the set in one batch,
records every episode's trace, audits it (:func:`cageverify.audit.audit`)
and returns the per-episode Table 3 metrics, the audit counts and a
time-headway histogram.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
from collections.abc import Callable, Sequence
from dataclasses import asdict
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from cageverify import __version__
from cageverify.audit import audit
from cageverify.campaign import policies, shards
from cageverify.errors import InputError
from cageverify.io import loads_toml
from cageverify.paper import PAPER_COLUMN_NAMES, PAPER_TABLE3, TABLE3_METRICS, paper_column
from cageverify.sim.lead import NaturalisticLead
from cageverify.sim.rollout import EpisodeSummary, rollout
from cageverify.sim.vector import SimConfig, naturalistic_start
from cageverify.spec import CageSpec
from cageverify.spec import load as load_spec

SET_FILE = "naturalistic.toml"
TH_BINS_S = np.linspace(0.0, 10.0, 201)  # [s] headway histogram bins, 0.05 s wide; TH >= 10 s in the last
TASK = "cageverify.campaign.naturalistic:run_shard"


class ScenarioSetError(InputError):
    """The shipped scenario set no longer matches what the simulator makes of its seeds."""


# ----------------------------------------------------------------- the fixed set

def lead_digest(lead_seed: int, cfg: SimConfig) -> tuple[str, int]:
    """SHA-256 of an episode's desired lead accelerations and emergency flags (all steps),
    and the number of emergency brakings in it."""
    dt = float(cfg.vehicle.dt_s)
    lead = NaturalisticLead(lead_seed, dt, cfg.lead, block=cfg.episode_steps)
    accel, emerg = lead.block_of_steps()
    starts = int(np.count_nonzero(np.diff(emerg.astype(np.int8), prepend=0) == 1))
    return hashlib.sha256(accel.astype("<f8").tobytes() + emerg.astype(np.uint8).tobytes()).hexdigest(), starts


def describe(seeds: Sequence[int], cfg: SimConfig | None = None) -> list[dict[str, Any]]:
    """What each seed fixes: its start and the digest of its lead sequence."""
    cfg = cfg or SimConfig()
    rows = []
    for s in seeds:
        st = naturalistic_start(int(s), cfg)
        digest, emergencies = lead_digest(st.lead_seed, cfg)
        rows.append({"seed": int(s), "friction": st.friction, "gap_m": st.gap_m, "v_host_mps": st.v_host_mps,
                     "v_lead_mps": st.v_lead_mps, "emergency_brakings": emergencies, "lead_sha256": digest})
    return rows


def render_set(seeds: Sequence[int]) -> str:
    """The text of the shipped set file (``python -m cageverify.campaign.naturalistic`` writes it)."""
    lines = ["# The naturalistic test set: 120 five-minute episodes (10 h), fixed seeds.",
             "# Each seed fixes its start and its whole lead sequence (lead_sha256); a test and",
             "# `cageverify evaluate naturalistic` check that the simulator still makes the same of them.",
             "# Regenerate (only on purpose, it changes the test): python -m cageverify.campaign.naturalistic",
             'name = "naturalistic-120"', f"episode_steps = {SimConfig().episode_steps}  # 5 min at 25 Hz", ""]
    for r in describe(seeds):
        lines += ["[[scenario]]", f"seed = {r['seed']}", f"friction = {r['friction']!r}",
                  f"gap_m = {r['gap_m']!r}", f"v_host_mps = {r['v_host_mps']!r}",
                  f"v_lead_mps = {r['v_lead_mps']!r}", f"emergency_brakings = {r['emergency_brakings']}",
                  f'lead_sha256 = "{r["lead_sha256"]}"', ""]
    return "\n".join(lines)


def load_set() -> list[dict[str, Any]]:
    """The rows of the shipped set file, read with :func:`cageverify.io.loads_toml`."""
    source = f"cageverify/campaigns/{SET_FILE}"
    text = resources.files("cageverify").joinpath("campaigns", SET_FILE).read_text(encoding="utf-8")
    rows = loads_toml(text, source).get("scenario")
    if not isinstance(rows, list):
        raise ScenarioSetError(source, "scenario", "missing, or not an array of tables ([[scenario]])")
    return list(rows)


def set_sha256() -> str:
    data = resources.files("cageverify").joinpath("campaigns", SET_FILE).read_bytes()
    return hashlib.sha256(data).hexdigest()


def verify_set(rows: Sequence[dict[str, Any]] | None = None) -> None:
    """Raise :class:`ScenarioSetError` if a seed no longer gives its recorded episode."""
    rows = list(rows) if rows is not None else load_set()
    now = describe([r["seed"] for r in rows])
    for i, (want, got) in enumerate(zip(rows, now, strict=True)):
        for k in ("friction", "gap_m", "v_host_mps", "v_lead_mps", "emergency_brakings", "lead_sha256"):
            if want[k] != got[k]:
                raise ScenarioSetError(f"cageverify/campaigns/{SET_FILE}", f"scenario[{i}].{k}",
                                       f"the simulator now gives {got[k]!r} for seed {want['seed']} "
                                       f"(recorded {want[k]!r}): the test set would silently change")


# ----------------------------------------------------------------- shards

def shard_list(refs: Sequence[policies.PolicyRef], spec: CageSpec, *, cage_enabled: bool = False,
               episodes: int = 120, shard_size: int = 30, traces: bool = True) -> list[shards.Shard]:
    """One shard per ``shard_size`` episodes per policy. A shard carries the policy's
    fingerprint, so a changed policy at the same path is never taken for a finished shard."""
    seeds = [int(r["seed"]) for r in load_set()]
    if not 1 <= episodes <= len(seeds):
        raise InputError(None, "episodes", f"must be in [1, {len(seeds)}], got {episodes}")
    if shard_size < 1:
        raise InputError(None, "shard-size", f"must be at least 1, got {shard_size}")
    seeds = seeds[:episodes]
    spec_text = Path(spec.source).read_text(encoding="utf-8")
    out = []
    for ref in refs:
        name, sha = policies.fingerprint(ref)
        for k in range(0, len(seeds), shard_size):
            out.append(shards.Shard(
                key=f"{shards.key_part(ref.label)}.{'caged' if cage_enabled else 'nocage'}.{k // shard_size:03d}",
                task=TASK,
                params={"policy": ref.text, "label": ref.label, "policy_class": name, "policy_sha256": sha,
                        "seeds": seeds[k:k + shard_size], "cage_enabled": cage_enabled,
                        "spec_toml": spec_text, "spec_source": Path(spec.source).name, "traces": traces}))
    return out


def run_shard(params: dict[str, Any], work: Path) -> dict[str, Any]:
    """The shard task: drive, trace, audit, summarise."""
    # the spec as a file in the shard's folder, so that every trace carries its text (audit needs it)
    spec_file = work / "spec" / params["spec_source"]
    spec_file.parent.mkdir(parents=True, exist_ok=True)
    spec_file.write_text(params["spec_toml"], encoding="utf-8")
    spec = load_spec(spec_file)
    policy = policies.load(params["policy"])
    name, sha = policies.policy_fingerprint(policy)
    if sha != params["policy_sha256"]:
        raise InputError(params["policy"], None, "the policy changed since the campaign was planned "
                         f"(sha256 {sha[:12]}, planned {params['policy_sha256'][:12]})")
    seeds = [int(s) for s in params["seeds"]]
    tdir = work / "traces" if params["traces"] else None
    rows = rollout(policy, seeds=seeds, spec=spec, cage_enabled=bool(params["cage_enabled"]), trace_dir=tdir)
    audits: list[dict[str, Any]] = []
    hist = np.zeros(TH_BINS_S.size - 1, dtype=np.int64)
    for r in rows:
        if r.trace is None:
            continue
        rep = audit(r.trace, spec)
        path = Path(r.trace)
        audits.append({"trace": path.relative_to(work).as_posix(), "clean": rep.clean,
                       "counts": {k: v for k, v in rep.counts.items() if v},
                       "sha256": hashlib.sha256(path.read_bytes()).hexdigest()})
        th = pq.read_table(path, columns=["th_s"]).column("th_s").to_numpy()
        hist += np.histogram(np.minimum(th[np.isfinite(th)], TH_BINS_S[-1]), bins=TH_BINS_S)[0]
    episodes = []
    for r in rows:
        d = asdict(r)
        d["trace"] = None if r.trace is None else Path(r.trace).relative_to(work).as_posix()
        episodes.append(d)
    return {"label": params["label"], "policy_class": name, "policy_sha256": sha, "episodes": episodes,
            "audits": audits, "th_histogram": hist.tolist()}


# ----------------------------------------------------------------- the table

def table3(rows: Sequence[EpisodeSummary | dict[str, Any]]) -> dict[str, float]:
    """The paper's Table 3 metrics over a set of episodes (means are over episodes)."""
    def col(k: str) -> np.ndarray:
        return np.array([r[k] if isinstance(r, dict) else getattr(r, k) for r in rows], dtype=np.float64)

    return {
        "min_gap_m": float(col("min_gap_m").min()), "mean_gap_m": float(col("mean_gap_m").mean()),
        "max_v_rel_mps": float(col("max_v_rel_mps").max()), "mean_v_rel_mps": float(col("mean_v_rel_mps").mean()),
        "min_th_s": float(col("min_th_s").min()), "mean_th_s": float(col("mean_th_s").mean()),
        "collisions": int(col("collided").sum()),
    }


def summarise(results: Sequence[dict[str, Any]], cage_enabled: bool) -> list[dict[str, Any]]:
    """Gather shard results per policy label, in first-seen order."""
    by: dict[str, list[dict[str, Any]]] = {}
    for r in results:
        by.setdefault(r["label"], []).append(r)
    out = []
    for label, parts in by.items():
        eps = [e for p in parts for e in p["episodes"]]
        audits = [a for p in parts for a in p["audits"]]
        steps = sum(int(e["steps"]) for e in eps)
        hist = np.sum([p["th_histogram"] for p in parts], axis=0)
        col = paper_column(label)
        counts = _add_counts([a["counts"] for a in audits])
        out.append({
            "label": label, "policy_class": parts[0]["policy_class"], "policy_sha256": parts[0]["policy_sha256"],
            "episodes": len(eps), "steps": steps, "hours": steps * 0.04 / 3600, "cage_enabled": cage_enabled,
            "metrics": table3(eps), "paper_column": col, "paper": PAPER_TABLE3.get(col) if col else None,
            "interventions": int(sum(int(e["interventions"]) for e in eps)),
            "intervention_rate": sum(int(e["interventions"]) for e in eps) / max(steps, 1),
            "audit": {"traces": len(audits), "clean": sum(bool(a["clean"]) for a in audits),
                      "violations": counts},
            "th_histogram": {"bins_s": TH_BINS_S.tolist(), "counts": hist.astype(int).tolist()},
        })
    return out


def _add_counts(parts: Sequence[dict[str, int]]) -> dict[str, int]:
    total: dict[str, int] = {}
    for part in parts:
        for k, v in part.items():
            total[k] = total.get(k, 0) + int(v)
    return total


def by_model(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Pool the seeds of each model (labels ``<model>/seed<k>``): the same metrics over all
    their episodes (means are over episodes, so episode-weighted means of the rows)."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault(r["label"].split("/")[0], []).append(r)
    out = []
    for model, rs in groups.items():
        n = sum(r["episodes"] for r in rs)

        def mean(k: str, rs: list[dict[str, Any]] = rs, n: int = n) -> float:
            return sum(r["metrics"][k] * r["episodes"] for r in rs) / n

        m = {"min_gap_m": min(r["metrics"]["min_gap_m"] for r in rs), "mean_gap_m": mean("mean_gap_m"),
             "max_v_rel_mps": max(r["metrics"]["max_v_rel_mps"] for r in rs),
             "mean_v_rel_mps": mean("mean_v_rel_mps"), "min_th_s": min(r["metrics"]["min_th_s"] for r in rs),
             "mean_th_s": mean("mean_th_s"), "collisions": sum(r["metrics"]["collisions"] for r in rs)}
        steps = sum(r["steps"] for r in rs)
        col = paper_column(model)
        out.append({"label": f"{model} ({len(rs)} seed{'s' if len(rs) > 1 else ''})" if len(rs) > 1 else model,
                    "episodes": n, "steps": steps, "hours": sum(r["hours"] for r in rs),
                    "cage_enabled": rs[0]["cage_enabled"], "metrics": m, "paper_column": col,
                    "paper": PAPER_TABLE3.get(col) if col else None,
                    "intervention_rate": sum(r["interventions"] for r in rs) / max(steps, 1),
                    "interventions": sum(r["interventions"] for r in rs),
                    "th_histogram": {"bins_s": rs[0]["th_histogram"]["bins_s"],
                                     "counts": np.sum([r["th_histogram"]["counts"] for r in rs], axis=0)
                                     .astype(int).tolist()},
                    "audit": {"traces": sum(r["audit"]["traces"] for r in rs),
                              "clean": sum(r["audit"]["clean"] for r in rs),
                              "violations": _add_counts([r["audit"].get("violations", {}) for r in rs])}})
    return out


def plot_headways(rows: Sequence[dict[str, Any]], path: Path, cage_enabled: bool) -> Path:
    """The distribution of the time headway over every step, one line per policy (or model)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cageverify.plot import save_figure

    fig, ax = plt.subplots(figsize=(7.2, 4.0))
    centres = (TH_BINS_S[:-1] + TH_BINS_S[1:]) / 2
    drawn = 0
    for j, r in enumerate(rows):
        counts = np.asarray(r["th_histogram"]["counts"], dtype=np.float64)
        total = counts.sum()
        if total > 0:
            drawn += 1
            ax.plot(centres, counts / total / np.diff(TH_BINS_S), color=f"C{j % 10}", lw=1.3, label=r["label"])
    ax.axvline(2.0, color="k", lw=0.8, ls="--")
    ax.axvline(1.6, color="r", lw=0.8, ls=":")
    ax.text(2.02, ax.get_ylim()[1] * 0.95, "2 s target", fontsize=7, va="top")
    ax.text(1.58, ax.get_ylim()[1] * 0.95, "TH cage releases (1.6 s)", fontsize=7, va="top", ha="right", color="r")
    ax.set_xlim(0, 4)
    ax.set_xlabel("time headway TH [s] (steps with TH >= 4 s not shown)")
    ax.set_ylabel("density [1/s]")
    ax.set_title(f"Headway over the naturalistic test, cages {'enabled' if cage_enabled else 'disabled'}")
    ax.grid(alpha=0.3)
    if drawn:  # a campaign without traces has no histogram to draw
        ax.legend(fontsize=7, ncol=2)
    return save_figure(fig, path)


def _cell(x: float | int | None, nd: int) -> str:
    if x is None:
        return "n/a"
    return str(int(x)) if nd == 0 else f"{x:.{nd}f}"


def render_markdown(rows: Sequence[dict[str, Any]]) -> str:
    """Table 3 layout: metrics down, policies across, each cell ``ours (paper)``."""
    head = ["metric"] + [f"{r['label']}" for r in rows]
    paper_names = [PAPER_COLUMN_NAMES.get(r["paper_column"] or "", "-") for r in rows]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head),
             "| paper's column | " + " | ".join(paper_names) + " |"]
    for key, name, unit, nd in TABLE3_METRICS:
        cells = []
        for r in rows:
            ours = _cell(r["metrics"][key], nd)
            theirs = _cell(r["paper"][key], nd) if r["paper"] else "n/a"
            cells.append(f"{ours} ({theirs})")
        lines.append(f"| {name}{f' [{unit}]' if unit else ''} | " + " | ".join(cells) + " |")
    lines.append("| episodes (hours) | " + " | ".join(f"{r['episodes']} ({r['hours']:.1f} h)" for r in rows) + " |")
    if any(r["cage_enabled"] for r in rows):
        lines.append("| cage interventions [% of steps] | "
                     + " | ".join(f"{100 * r['intervention_rate']:.3f}" for r in rows) + " |")
    lines.append("| traces audited: clean / all | "
                 + " | ".join(f"{r['audit']['clean']} / {r['audit']['traces']}" for r in rows) + " |")
    lines.append("| audit findings [steps] | " + " | ".join(
        ", ".join(f"{k} {v}" for k, v in sorted(r["audit"].get("violations", {}).items())) or "none"
        for r in rows) + " |")
    cage = "enabled" if any(r["cage_enabled"] for r in rows) else "disabled, as in the paper"
    return ("Naturalistic test, cages " + cage + ". Each cell: ours (the paper's Table 3). A trace is clean "
            "when `cageverify audit` finds nothing, a collision included.\n\n"
            + "\n".join(lines) + "\n")


def render_csv(rows: Sequence[dict[str, Any]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["policy", "paper_column", "metric", "ours", "paper", "episodes", "cage_enabled"])
    for r in rows:
        for key, _, _, _ in TABLE3_METRICS:
            w.writerow([r["label"], r["paper_column"] or "", key, r["metrics"][key],
                        "" if not r["paper"] else r["paper"][key], r["episodes"], r["cage_enabled"]])
    return buf.getvalue()


#: the summary set a naturalistic campaign writes
SUMMARY = ("table.md", "headway.png", "table.csv", "table.json")


def evaluate(refs: Sequence[policies.PolicyRef], spec: CageSpec, out_dir: Path, *, cage_enabled: bool = False,
             episodes: int = 120, shard_size: int = 30, traces: bool = True, backend: str = "local",
             jobs: int = 1, address: str | None = None, fresh: bool = False,
             progress: Callable[[int, int, str], None] | None = None) -> list[dict[str, Any]]:
    """Plan, run (or resume) and summarise a naturalistic campaign; write table.{md,csv,json}
    and headway.png, as one set."""
    from cageverify.io import atomic_write_text

    verify_set()
    plan = shard_list(refs, spec, cage_enabled=cage_enabled, episodes=episodes, shard_size=shard_size,
                      traces=traces)
    meta = {"campaign": "naturalistic", "set_sha256": set_sha256(), "spec_sha256": spec.sha256}
    results = shards.run(plan, out_dir, backend=backend, jobs=jobs, address=address, meta=meta, fresh=fresh,
                         summary=SUMMARY, progress=progress)
    rows = summarise(results, cage_enabled)
    doc = {"campaign": "naturalistic", "cageverify": __version__, "set": SET_FILE, "set_sha256": set_sha256(),
           "spec": {"name": spec.name, "sha256": spec.sha256}, "cage_enabled": cage_enabled, "policies": rows,
           "models": by_model(rows)}
    md = render_markdown(rows)
    if any("/" in r["label"] for r in rows):
        md += "\nSeeds of each model pooled:\n\n" + render_markdown(by_model(rows)).split("\n\n", 1)[1]
    with shards.summary_set(out_dir) as pending:
        atomic_write_text(pending / "table.md", md)
        plot_headways(by_model(rows) if any("/" in r["label"] for r in rows) else rows, pending / "headway.png",
                      cage_enabled)
        atomic_write_text(pending / "table.csv", render_csv(rows))
        atomic_write_text(pending / "table.json", json.dumps(doc, indent=2) + "\n")
    return rows


if __name__ == "__main__":  # regenerate the shipped set (changes the test: do it on purpose only)
    from cageverify.io import atomic_write_text

    target = Path(__file__).resolve().parents[1] / "campaigns" / SET_FILE
    atomic_write_text(target, render_set([1_000_000 + i for i in range(120)]))
    print(f"wrote {target}")
