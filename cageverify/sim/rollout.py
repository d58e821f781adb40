"""Run a policy for a batch of episodes, optionally recording one trace per episode."""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cageverify.io import safe_component
from cageverify.sim.policies import Policy
from cageverify.sim.scenario import Scenario
from cageverify.sim.vector import SimConfig, VectorFollowing
from cageverify.spec import CageSpec
from cageverify.spec import resolve as resolve_spec
from cageverify.trace import BOOL_COLUMNS, FLOAT_COLUMNS, TraceWriter

log = logging.getLogger(__name__)

CHUNK = 4096  # rows buffered per episode before they are streamed to its trace


@dataclass(frozen=True)
class EpisodeSummary:
    index: int
    seed: int | None
    scenario: str | None
    steps: int
    collided: bool
    episode_return: float
    interventions: int
    trace: str | None
    # the paper's Table 3 metrics over the episode's steps (pre-step states)
    min_gap_m: float = float("nan")
    mean_gap_m: float = float("nan")
    max_v_rel_mps: float = float("nan")
    mean_v_rel_mps: float = float("nan")
    min_th_s: float = float("nan")
    mean_th_s: float = float("nan")  # over steps with a finite TH
    min_ttc_s: float = float("inf")  # over steps with a finite TTC (closing in)
    impact_speed_mps: float = 0.0  # v_host - v_lead on the colliding step; 0 without a collision


def policy_fingerprint(policy: object) -> tuple[str, str]:
    """(name, sha256) of a policy: of its weights where it has them, else of its parameters."""
    name = type(policy).__name__
    fp = getattr(policy, "fingerprint", None)
    if callable(fp):
        return name, str(fp())
    try:
        desc = json.dumps(asdict(policy), sort_keys=True, default=str)  # type: ignore[call-overload]
    except TypeError:
        desc = repr(policy)
    return name, hashlib.sha256(f"{name}:{desc}".encode()).hexdigest()


def rollout(policy: Policy, *, seeds: Sequence[int] | None = None, scenarios: Sequence[Scenario] | None = None,
            spec: CageSpec | None = None, cage_enabled: bool = True, config: SimConfig | None = None,
            trace_dir: str | Path | None = None, trace_names: Sequence[str] | None = None,
            progress: Callable[[int, int], None] | None = None) -> list[EpisodeSummary]:
    """Drive ``policy`` in one batch of episodes (one per seed, or per scenario)."""
    spec = spec if spec is not None else resolve_spec(None)
    if (seeds is None) == (scenarios is None):
        raise ValueError("give either seeds or scenarios")
    n = len(seeds) if seeds is not None else len(scenarios or [])
    if n == 0:
        raise ValueError("no episodes to run")
    env = VectorFollowing(n, spec, cage_enabled=cage_enabled, config=config)
    if seeds is not None:
        obs = env.reset(list(seeds))
    else:
        obs = env.reset(None, scenarios=list(scenarios or []))
    reset = getattr(policy, "reset", None)
    if callable(reset):
        reset()  # stateful policies (observation windows) start new episodes
    pname, psha = policy_fingerprint(policy)
    names = [c.name for c in spec.cages]
    writers: list[TraceWriter | None] = [None] * n
    if trace_dir is not None:
        tdir = Path(trace_dir)
        for i in range(n):
            label = trace_names[i] if trace_names else (
                f"seed{seeds[i]}" if seeds is not None else (scenarios or [])[i].name)
            meta = {
                "spec": {"name": spec.name, "sha256": spec.sha256, "toml": _spec_text(spec)},
                "policy": {"name": pname, "sha256": psha},
                "seed": None if seeds is None else int(seeds[i]),
                "scenario": None if scenarios is None else {"name": scenarios[i].name,
                                                             "toml": scenarios[i].to_toml()},
                "dt_s": env.dt, "cage_enabled": cage_enabled,
                "vehicle": env.cfg.vehicle.to_json(),
                "lead": asdict(env.cfg.lead),
            }
            writers[i] = TraceWriter(tdir / f"{safe_component(label, None, 'trace name')}.parquet", names, meta)
    cols = [*FLOAT_COLUMNS, *[f"cage_{c}" for c in names], *BOOL_COLUMNS]
    buf = {c: np.empty((n, CHUNK), dtype=bool if c in BOOL_COLUMNS else np.float64) for c in cols}
    buf["step"] = np.empty((n, CHUNK), dtype=np.int64)
    start = np.zeros(n, dtype=np.int64)  # first buffered step of each episode
    returns = np.zeros(n)
    interventions = np.zeros(n, dtype=np.int64)
    min_gap, sum_gap = np.full(n, np.inf), np.zeros(n)
    max_vrel, sum_vrel = np.full(n, -np.inf), np.zeros(n)
    min_th, sum_th, n_th = np.full(n, np.inf), np.zeros(n), np.zeros(n, dtype=np.int64)
    min_ttc, impact = np.full(n, np.inf), np.zeros(n)
    k: int = 0
    total = int(env.limit.max())
    try:
        while not env.done.all():
            running = ~env.done
            obs, reward, _term, _trunc, info = env.step(policy(obs))
            returns += reward
            interventions += info["intervened"] & running
            gap, vrel, th = info["pre:gap_m"], info["pre:v_host_mps"] - info["pre:v_lead_mps"], info["th_s"]
            min_gap = np.where(running, np.minimum(min_gap, gap), min_gap)
            sum_gap += np.where(running, gap, 0.0)
            max_vrel = np.where(running, np.maximum(max_vrel, vrel), max_vrel)
            sum_vrel += np.where(running, vrel, 0.0)
            fin = running & np.isfinite(th)
            min_th = np.where(fin, np.minimum(min_th, th), min_th)
            sum_th += np.where(fin, th, 0.0)
            n_th += fin
            min_ttc = np.where(running, np.minimum(min_ttc, info["ttc_s"]), min_ttc)
            # closing speed at impact: of the post-step state, when the bumpers met
            impact = np.where(running & info["collision"], info["v_host_mps"] - info["v_lead_mps"], impact)
            if trace_dir is not None:
                j = int(k % CHUNK)
                for c, arr in trace_row(info, env.dt, names).items():
                    buf[c][:, j] = arr
                finished = running & env.done
                if j == CHUNK - 1 or finished.any():
                    for e in np.flatnonzero(running & (finished | (j == CHUNK - 1))).tolist():
                        _flush(writers[e], buf, e, int(start[e]), k)
                        start[e] = k + 1
                    for e in np.flatnonzero(finished).tolist():
                        _close(writers[e], env, e)
            k += 1
            if progress is not None:
                progress(k, total)
    except BaseException:
        for w in writers:
            if w is not None:
                w.abort()
        raise
    out = []
    for i in range(n):
        w = writers[i]
        out.append(EpisodeSummary(
            index=i, seed=None if seeds is None else int(seeds[i]),
            scenario=None if scenarios is None else scenarios[i].name, steps=int(env.t[i]),
            collided=bool(env.collided[i]), episode_return=float(returns[i]),
            interventions=int(interventions[i]), trace=str(w.path) if w is not None else None,
            min_gap_m=float(min_gap[i]), mean_gap_m=float(sum_gap[i] / max(env.t[i], 1)),
            max_v_rel_mps=float(max_vrel[i]), mean_v_rel_mps=float(sum_vrel[i] / max(env.t[i], 1)),
            min_th_s=float(min_th[i]), mean_th_s=float(sum_th[i] / max(n_th[i], 1)),
            min_ttc_s=float(min_ttc[i]), impact_speed_mps=float(impact[i])))
    return out


def trace_row(info: dict[str, np.ndarray], dt: float, cage_names: Sequence[str]) -> dict[str, np.ndarray]:
    """The trace columns of one :meth:`VectorFollowing.step` (per env): the pre-step
    state the cage saw, its decisions, and the step's outcome."""
    row = {
        "step": info["step"], "t_s": info["step"] * dt,
        "gap_m": info["pre:gap_m"], "v_host_mps": info["pre:v_host_mps"],
        "v_lead_mps": info["pre:v_lead_mps"], "a_host_mps2": info["pre:a_host_mps2"],
        "a_lead_mps2": info["a_lead_mps2"], "mu": info["mu"], "th_s": info["th_s"],
        "ttc_s": info["ttc_s"], "action": info["action"], "throttle": info["throttle"],
        "brake": info["brake"], "intervened": info["intervened"], "fault": info["fault"],
        "cage_enabled": info["cage_enabled"], "collision": info["collision"],
    }
    row.update({f"cage_{c}": info[f"cage:{c}"] for c in cage_names})
    return row


def _flush(w: TraceWriter | None, buf: dict[str, np.ndarray], i: int, first: int, last: int) -> None:
    if w is None:
        return
    lo, hi = first % CHUNK, last % CHUNK + 1
    w.append({c: a[i, lo:hi] for c, a in buf.items()})


def _close(w: TraceWriter | None, env: VectorFollowing, i: int) -> None:
    if w is None:
        return
    final = {"gap_m": float(env.gap[i]), "v_host_mps": float(env.v[i]), "a_host_mps2": float(env.a[i]),
             "v_lead_mps": float(env.v_lead[i]), "steps": int(env.t[i]), "collided": bool(env.collided[i])}
    w.close(final_state=final)
    log.info("wrote %s", w.path)


def _spec_text(spec: CageSpec) -> str | None:
    try:
        return Path(spec.source).read_text(encoding="utf-8")
    except OSError:
        return None


def as_json(rows: list[EpisodeSummary]) -> list[dict[str, Any]]:
    return [asdict(r) for r in rows]
