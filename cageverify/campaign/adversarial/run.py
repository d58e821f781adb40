"""One adversary run: an A2C adversary trained against a fixed follower, its episodes
recorded, its findings (collisions, near misses) saved as replayable cases."""

from __future__ import annotations

import hashlib
import io
import json
import logging
import math
from collections.abc import Callable, Mapping
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from cageverify.campaign.adversarial.adversary import (
    SPEED_RANGES,
    AdversaryConfig,
    AdversaryConfigError,
    adversary_nets,
    adversary_reward,
    lead_command,
    observation,
    sim_config,
    time_headway,
)
from cageverify.errors import InternalError
from cageverify.io import atomic_write_bytes, atomic_write_text
from cageverify.sim.policies import Policy
from cageverify.sim.rollout import policy_fingerprint, trace_row
from cageverify.sim.scenario import Scenario
from cageverify.sim.vector import SimConfig, VectorFollowing
from cageverify.spec import CageSpec
from cageverify.spec import resolve as resolve_spec
from cageverify.trace import BOOL_COLUMNS, FLOAT_COLUMNS, TraceWriter
from cageverify.train.a2c import A2C, RolloutBuffer, episode_seed, seeded_init, single_thread

log = logging.getLogger(__name__)

RESULT_VERSION = 1


class _Record:
    """Per-env buffers of one round: every trace column, the lead command and the follower action."""

    def __init__(self, n: int, steps: int, cage_names: list[str]) -> None:
        self.cage_names = cage_names
        cols = [*FLOAT_COLUMNS, *[f"cage_{c}" for c in cage_names], *BOOL_COLUMNS]
        self.cols = {c: np.zeros((n, steps), dtype=bool if c in BOOL_COLUMNS else np.float64) for c in cols}
        self.cols["step"] = np.zeros((n, steps), dtype=np.int64)
        self.cmd = np.zeros((n, steps))
        self.init: list[dict[str, float]] = [{} for _ in range(n)]

    def start(self, env: VectorFollowing, i: int) -> None:
        self.init[i] = {"gap_m": float(env.gap[i]), "v_host_mps": float(env.v[i]), "v_lead_mps": float(env.v_lead[i]),
                        "a_host_mps2": float(env.a[i]), "friction": float(env.mu[i])}

    def add(self, info: dict[str, np.ndarray], running: np.ndarray, dt: float) -> None:
        idx = np.flatnonzero(running)
        k = info["step"][idx]
        for c, arr in trace_row(info, dt, self.cage_names).items():
            self.cols[c][idx, k] = arr[idx]
        self.cmd[idx, k] = info["lead_cmd"][idx]


def _npy_bytes(a: np.ndarray) -> bytes:
    b = io.BytesIO()
    np.save(b, a, allow_pickle=False)
    return b.getvalue()


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _spec_text(spec: CageSpec) -> str | None:
    try:
        return Path(spec.source).read_text(encoding="utf-8")
    except OSError:
        return None


def _save_case(out_dir: Path, kind: str, episode: int, rec: _Record, i: int, steps: int, env: VectorFollowing,
               spec: CageSpec, sim: SimConfig, cfg: AdversaryConfig, meta: dict[str, Any],
               final: dict[str, Any], min_th: float) -> str:
    rel = f"cases/{kind}_{episode:05d}"
    folder = out_dir / rel
    folder.mkdir(parents=True, exist_ok=True)
    dt = env.dt
    init = rec.init[i]
    cmd = rec.cmd[i, :steps]
    scn = Scenario(
        name=f"adversarial_{meta['speed_range']}_seed{meta['seed']}_ep{episode}",
        description=(f"{kind} found by the A2C adversary (speed range {meta['speed_range']}, run seed "
                     f"{meta['seed']}, episode {episode}) against {meta['policy']['name']} "
                     f"{meta['policy']['sha256'][:12]}"),
        duration_s=steps * dt, friction=init["friction"], gap_m=init["gap_m"], v_host_mps=init["v_host_mps"],
        v_lead_mps=init["v_lead_mps"], a_host_mps2=init["a_host_mps2"], profile="acceleration",
        times_s=tuple(float(t) for t in np.arange(steps) * dt), values=tuple(float(a) for a in cmd))
    if scn.steps(dt) != steps or not np.array_equal(scn.lead_accel(dt), cmd):
        raise InternalError(f"{rel}: the scenario does not reproduce the recorded lead accelerations")
    toml = scn.to_toml()
    atomic_write_text(folder / "scenario.toml", toml)
    actions = np.ascontiguousarray(rec.cols["action"][i, :steps])
    npy = _npy_bytes(actions)
    atomic_write_bytes(folder / "actions.npy", npy)
    tmeta = {
        "spec": {"name": spec.name, "sha256": spec.sha256, "toml": _spec_text(spec)},
        "policy": meta["policy"], "seed": None, "scenario": {"name": scn.name, "toml": toml},
        "dt_s": dt, "cage_enabled": cfg.cage_enabled, "vehicle": sim.vehicle.to_json(), "lead": asdict(sim.lead),
        "adversary": {"run_seed": meta["seed"], "episode": episode, "speed_range": meta["speed_range"],
                      "episode_seed": meta["episode_seed"], "kind": kind},
    }
    w = TraceWriter(folder / "trace.parquet", rec.cage_names, tmeta)
    try:
        w.append({c: a[i, :steps] for c, a in rec.cols.items()})
        w.close(final_state=final)
    except BaseException:
        w.abort()
        raise
    case = {
        "version": RESULT_VERSION, "kind": kind, "episode": episode, "episode_seed": meta["episode_seed"],
        "run_seed": meta["seed"], "speed_range": meta["speed_range"], "policy": meta["policy"],
        "spec": {"name": spec.name, "sha256": spec.sha256}, "cage_enabled": cfg.cage_enabled,
        "episode_steps": cfg.episode_steps, "steps": steps, "collided": bool(final["collided"]), "min_th_s": min_th,
        "files": {"scenario": "scenario.toml", "actions": "actions.npy", "trace": "trace.parquet"},
        "sha256": {"scenario.toml": _sha(toml.encode()), "actions.npy": _sha(npy),
                   "trace.parquet": _sha((folder / "trace.parquet").read_bytes())},
    }
    atomic_write_text(folder / "case.json", json.dumps(case, indent=2, sort_keys=True) + "\n")
    return rel


# ---------------------------------------------------------------- one adversary run


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None


def run_adversary(policy_ref: str, *, speed_range: str, seed: int, episodes: int, out_dir: str | Path,
                  config: AdversaryConfig | Mapping[str, Any] | None = None,
                  progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Train one A2C adversary for ``episodes`` episodes against the follower ``policy_ref``.

    ``policy_ref`` is a :mod:`cageverify.campaign.policies` reference (``idm``,
    a policy folder, an ONNX card), loaded here. ``config``: an
    :class:`AdversaryConfig` or a JSON-able mapping of its fields (missing
    ones default). Returns the JSON-able result (also written atomically to
    ``out_dir/result.json``); the same arguments give the same result bit for bit.
    """
    from cageverify.campaign.policies import load, parse

    ref = parse(policy_ref)
    return adversary_run(load(ref), policy_ref=ref.text, speed_range=speed_range, seed=seed, episodes=episodes,
                         out_dir=out_dir, config=config, progress=progress)


def adversary_run(policy: Policy, *, speed_range: str, seed: int, episodes: int, out_dir: str | Path,
                  config: AdversaryConfig | Mapping[str, Any] | None = None, policy_ref: str | None = None,
                  fingerprint: tuple[str, str] | None = None,
                  progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """:func:`run_adversary` on a policy object (``policy_ref`` only recorded, for replays)."""
    cfg = config if isinstance(config, AdversaryConfig) else AdversaryConfig.from_json(config or {})
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise AdversaryConfigError(None, "episodes", f"must be a positive integer, got {episodes!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise AdversaryConfigError(None, "seed", f"must be a non-negative integer, got {seed!r}")
    sim = sim_config(cfg, speed_range)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    spec = resolve_spec(cfg.spec)
    pname, psha = fingerprint or policy_fingerprint(policy)
    pmeta = {"ref": policy_ref, "name": pname, "sha256": psha}
    n = min(cfg.num_envs, episodes)
    env = VectorFollowing(n, spec, cage_enabled=cfg.cage_enabled, config=sim)
    dt = env.dt
    cage_names = [c.name for c in spec.cages]
    # ---- seeding: networks from torch's seed (forked), noise from numpy, episode i from (seed, i)
    pol_net, val_net = seeded_init(seed, lambda: adversary_nets(cfg))
    agent = A2C(cfg.a2c, pol_net, val_net, np.random.SeedSequence([seed, 0xAD7]))
    reset = getattr(policy, "reset", None)
    min_th_all: list[float | None] = []
    collided_all: list[bool] = []
    steps_all: list[int] = []
    seeds_all: list[int] = []
    cases: list[dict[str, Any]] = []
    saved = {"collision": 0, "near_miss": 0}
    counts = {"collision": 0, "near_miss": 0}
    buf = RolloutBuffer()
    with single_thread():
        for first in range(0, episodes, n):
            eps = list(range(first, min(first + n, episodes)))
            k = len(eps)
            ep_seeds = [episode_seed(seed, e) for e in eps]
            obs_f = env.reset(ep_seeds, indices=list(range(k)))
            if callable(reset):
                reset()  # every episode of the round starts now, as in a fresh rollout
            rec = _Record(n, cfg.episode_steps, cage_names)
            for i in range(k):
                rec.start(env, i)
            a_lead = np.zeros(n)
            obs_a = observation(env, a_lead)
            min_th = np.where(~env.done, time_headway(env.gap, env.v, env.v_lead), np.inf)
            while not env.done.all():
                running = ~env.done
                raw, u = agent.sample(obs_a)
                cmd = lead_command(u, env.v_lead, cfg, sim)
                act = np.asarray(policy(obs_f), dtype=np.float64).reshape(n)
                obs_f, _r, term, trunc, info = env.step(act, lead_accel=cmd)
                rec.add(info, running, dt)
                th = time_headway(env.gap, env.v, env.v_lead)
                min_th = np.where(running, np.minimum(min_th, th), min_th)
                a_lead = np.where(running, info["a_lead_mps2"], 0.0)
                nobs_a = observation(env, a_lead)
                r_a = adversary_reward(th, cfg.reward_cap)
                buf.add(obs_a, raw, r_a * cfg.a2c.reward_scale, nobs_a, term, term | trunc, running)
                obs_a = nobs_a
                if len(buf) >= cfg.a2c.n_steps or env.done.all():
                    agent.update(buf.take())
            for i, e in enumerate(eps):
                steps = int(env.t[i])
                hit = bool(env.collided[i])
                m = float(min_th[i])
                kind = "collision" if hit else ("near_miss" if m < cfg.near_miss_th_s else None)
                min_th_all.append(_finite(m))
                collided_all.append(hit)
                steps_all.append(steps)
                seeds_all.append(ep_seeds[i])
                if kind is None:
                    continue
                counts[kind] += 1
                if saved[kind] >= cfg.max_saved_per_kind:
                    continue
                saved[kind] += 1
                final = {"gap_m": float(env.gap[i]), "v_host_mps": float(env.v[i]), "a_host_mps2": float(env.a[i]),
                         "v_lead_mps": float(env.v_lead[i]), "steps": steps, "collided": hit}
                meta = {"speed_range": speed_range, "seed": seed, "policy": pmeta, "episode_seed": ep_seeds[i]}
                rel = _save_case(out, kind, e, rec, i, steps, env, spec, sim, cfg, meta, final, m)
                cases.append({"kind": kind, "episode": e, "path": rel, "min_th_s": _finite(m), "steps": steps})
            if progress is not None:
                progress(eps[-1] + 1, episodes)
    v_min, v_max = SPEED_RANGES[speed_range]
    finite = [x for x in min_th_all if x is not None]
    result: dict[str, Any] = {
        "kind": "adversarial", "version": RESULT_VERSION,
        "policy": pmeta, "speed_range": speed_range, "v_lead_range_mps": [v_min, v_max],
        "seed": seed, "episodes": episodes, "config": cfg.to_json(),
        "spec": {"name": spec.name, "sha256": spec.sha256}, "cage_enabled": cfg.cage_enabled,
        "episode_seeds": seeds_all, "min_th_s": min_th_all, "collision": collided_all, "steps": steps_all,
        "collisions": counts["collision"], "near_misses": counts["near_miss"],
        "first_collision_episode": next((i for i, c in enumerate(collided_all) if c), None),
        "min_th_overall_s": min(finite) if finite else None,
        "cases": cases, "adversary_updates": agent.updates, "adversary_sha256": agent.state_sha256(),
    }
    atomic_write_text(out / "result.json", json.dumps(result, indent=2) + "\n")
    log.info("adversary %s %s seed %d: %d collisions, %d near misses in %d episodes", pname, speed_range, seed,
             counts["collision"], counts["near_miss"], episodes)
    return result


__all__ = ["RESULT_VERSION", "adversary_run", "run_adversary"]
