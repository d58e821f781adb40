"""Adversarial testing (the paper's Section 4.3): an A2C agent drives the lead to make the follower crash.

The adversary (after Kuutti et al. 2020's Adversarial Testing Framework) is
trained with :class:`cageverify.train.a2c.A2C` against a *fixed* follower
policy; its training curve is the test: the minimum time headway of every
adversary training episode (the paper's Figures 7-10).

============  ==================================================================
observation   [v_lead, v_host, v_rel, TH, a_lead] of the state the adversary acts
              in: lead and host speed [m/s], v_rel = v_host - v_lead [m/s], TH =
              gap / v_host capped at 10 s [s], the lead acceleration applied in
              the previous step [m/s^2] (0 at the start); divided by
              :data:`OBS_SCALE` before the first layer
action        u in [-1, 1] (the clipped Gaussian sample), mapped linearly to a
              desired lead acceleration a_des = a_min + (u + 1) / 2 (a_max - a_min),
              default [-6, 2] m/s^2: the naturalistic envelope including emergency
              braking; then the lead's speed governor
              (:func:`cageverify.sim.lead.governor`, no emergency bypass) keeps the
              lead in the speed range, and the governed value is fed to
              :meth:`VectorFollowing.step` as ``lead_accel`` (the dynamics still
              cap any deceleration at mu g)
reward        r_A = min(1 / TH, 100) of the state after the step (the paper's
              eq. for r_A); TH = 0 at contact (gap <= 0) gives 100; a host at
              rest (v_host = 0, gap > 0) has TH = +inf and gives 0, the cage
              rules' semantics (``cageverify.rules.metrics``)
speed range   "training": v_lead in [17, 40] m/s, "low": [12, 30] m/s (paper);
              the simulator's :class:`LeadParams` get the range, so initial
              states are drawn in it too
episode       ``episode_steps`` steps (default 1500 = 60 s at 25 Hz; the paper
              gives no length) or until a collision; ``num_envs`` episodes run
              in parallel, in rounds (every episode of a round starts together,
              so a stateful follower is reset exactly as for a fresh rollout)
initial state the simulator's naturalistic draw in the speed range: v_lead uniform,
              v_host = v_lead + U[-3, 3] m/s, TH U[1.5, 3] s (``init_headway_s``),
              mu U[0.4, 1.0]; episode i of run seed s starts from seed (s, i)
min TH        of an episode: the minimum over every state it visits, the initial
              one and the state after each step (so a collision gives 0; an
              episode the adversary never pushes below its start reports the
              initial TH, which can be as low as 1.5 s)
============  ==================================================================

Findings: an episode that collides, or whose min TH is below
``near_miss_th_s`` (default 0.5 s, where the paper's TH cage brakes fully)
without colliding, is a *collision* or a *near miss*. The first
``max_saved_per_kind`` of each kind (default 5) are saved under
``out_dir/cases/<kind>_<episode>/``:

* ``scenario.toml``: a :class:`~cageverify.sim.scenario.Scenario`, profile
  "acceleration", with one point per step at t_s = k dt (``np.arange(n) * dt``)
  holding the exact governed lead acceleration applied, and the episode's
  initial state and friction;
* ``actions.npy``: the follower's actions, one per step (float64);
* ``trace.parquet``: the episode as it ran (a :class:`~cageverify.trace.TraceWriter`
  trace, columns and ``final_state`` as :func:`~cageverify.sim.rollout.rollout` writes them);
* ``case.json``: what the case is and where it came from.

:func:`replay_case` re-runs the scenario through ``rollout`` with a policy
replaying the recorded actions and requires the result to equal the saved
trace bit for bit; a case that does not replay raises
:class:`~cageverify.errors.InternalError` (it is a bug, never a finding). It
also replays the real follower, loaded fresh, and reports whether that
matches too (torch may round differently for another batch size).
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import math
import tempfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from cageverify import rules
from cageverify.errors import InputError, InternalError
from cageverify.io import (
    atomic_write_bytes,
    atomic_write_text,
    load_json,
    printable,
    read_bytes,
    safe_component,
)
from cageverify.ops import NumpyOps
from cageverify.sim.lead import LeadParams, governor
from cageverify.sim.policies import Policy, ReplayPolicy
from cageverify.sim.rollout import policy_fingerprint, rollout, trace_row
from cageverify.sim.scenario import Scenario
from cageverify.sim.scenario import load as load_scenario
from cageverify.sim.vector import SimConfig, VectorFollowing
from cageverify.spec import CageSpec, Metric
from cageverify.spec import resolve as resolve_spec
from cageverify.trace import BOOL_COLUMNS, FLOAT_COLUMNS, TraceWriter, read_meta
from cageverify.train.a2c import (
    A2C,
    MLP,
    A2CConfig,
    RolloutBuffer,
    episode_seed,
    seeded_init,
    single_thread,
)

log = logging.getLogger(__name__)

RESULT_VERSION = 1
#: lead speed ranges of the paper's adversarial tests [m/s]
SPEED_RANGES: dict[str, tuple[float, float]] = {"training": (17.0, 40.0), "low": (12.0, 30.0)}
#: divides [v_lead, v_host, v_rel, TH, a_lead] before the adversary's first layer: m/s, m/s, m/s, s, m/s^2
OBS_SCALE = (40.0, 40.0, 10.0, 5.0, 5.0)
TH_OBS_CAP_S = 10.0  # [s] TH cap in the observation


class AdversaryConfigError(InputError):
    """An adversary configuration or speed range that is malformed."""


def _default_a2c() -> A2CConfig:
    # rewards reach 100 per step near contact: scaled by 0.1 for learning so values stay O(10-100)
    return A2CConfig(n_steps=16, lr=7e-4, ent_coef=0.0, init_log_std=-0.5, reward_scale=0.1)


@dataclass(frozen=True)
class AdversaryConfig:
    """Everything an adversary run depends on besides the follower, speed range, seed and episodes."""

    a2c: A2CConfig = field(default_factory=_default_a2c)
    hidden: int = 64  # units in each of the 2 tanh layers of the policy and of the value net
    num_envs: int = 16  # episodes run in parallel (one round)
    episode_steps: int = 1500  # [steps] 60 s at 25 Hz (the paper gives no length)
    a_min_mps2: float = -6.0  # [m/s^2] desired lead acceleration at u = -1 (emergency braking, PAPER.md)
    a_max_mps2: float = 2.0  # [m/s^2] at u = +1 (the naturalistic maximum)
    reward_cap: float = 100.0  # r_A = min(1 / TH, reward_cap) (the paper's 100)
    near_miss_th_s: float = 0.5  # [s] min TH below this without a collision is a near miss
    max_saved_per_kind: int = 5  # collision and near-miss cases saved per run (each)
    cage_enabled: bool = False  # the paper tests with the cages disabled
    spec: str = "kuutti2021"  # the cage spec (used when cage_enabled, and recorded in traces)
    init_headway_s: tuple[float, float] = (1.5, 3.0)  # [s] initial TH drawn per episode (the simulator's default)

    def __post_init__(self) -> None:
        for f in ("hidden", "num_envs", "episode_steps"):
            if getattr(self, f) < 1:
                raise AdversaryConfigError(None, f, "must be at least 1")
        if self.max_saved_per_kind < 0:
            raise AdversaryConfigError(None, "max_saved_per_kind", "must be >= 0")
        for f in ("a_min_mps2", "a_max_mps2", "reward_cap", "near_miss_th_s"):
            if not math.isfinite(getattr(self, f)):
                raise AdversaryConfigError(None, f, "must be a finite number")
        if not -12.0 <= self.a_min_mps2 < self.a_max_mps2 <= 12.0:
            raise AdversaryConfigError(None, "a_min_mps2", "need -12 <= a_min < a_max <= 12 m/s^2 "
                                       "(the range a scenario file may hold)")
        lo, hi = self.init_headway_s
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
            raise AdversaryConfigError(None, "init_headway_s", "need 0 < low <= high")
        if self.reward_cap <= 0 or self.near_miss_th_s < 0:
            raise AdversaryConfigError(None, "reward_cap", "reward_cap must be > 0 and near_miss_th_s >= 0")

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, doc: Mapping[str, Any]) -> AdversaryConfig:
        """From a JSON-able mapping of (some of) the fields; ``a2c`` may be a mapping too."""
        known = {f.name for f in fields(cls)}
        vals: dict[str, Any] = {}
        for k, v in doc.items():
            if k not in known:
                raise AdversaryConfigError(None, k, "unknown adversary config field")
            vals[k] = v
        a2c = vals.get("a2c")
        if isinstance(a2c, Mapping):
            a_known = {f.name for f in fields(A2CConfig)}
            for k in a2c:
                if k not in a_known:
                    raise AdversaryConfigError(None, f"a2c.{k}", "unknown A2C field")
            try:
                vals["a2c"] = A2CConfig(**{**asdict(_default_a2c()), **a2c})
            except (TypeError, ValueError) as err:
                raise AdversaryConfigError(None, "a2c", str(err)) from None
        if "init_headway_s" in vals:
            try:
                lo, hi = (float(x) for x in vals["init_headway_s"])
            except (TypeError, ValueError):
                raise AdversaryConfigError(None, "init_headway_s", "expected [low, high]") from None
            vals["init_headway_s"] = (lo, hi)
        try:
            return cls(**vals)
        except TypeError as err:
            raise AdversaryConfigError(None, None, str(err)) from None


def lead_speed_range(name: str) -> tuple[float, float]:
    try:
        return SPEED_RANGES[name]
    except KeyError:
        raise AdversaryConfigError(None, "speed_range",
                                   f"unknown speed range {name!r} (allowed: {', '.join(SPEED_RANGES)})") from None


def sim_config(cfg: AdversaryConfig, speed: str) -> SimConfig:
    """The simulator of an adversary run: the lead's speed range set, so initial states are drawn in it."""
    v_min, v_max = lead_speed_range(speed)
    return SimConfig(lead=LeadParams(v_min_mps=v_min, v_max_mps=v_max), episode_steps=cfg.episode_steps,
                     init_headway_s=cfg.init_headway_s)


# ---------------------------------------------------------------- the adversary's MDP


def time_headway(gap_m: np.ndarray, v_host_mps: np.ndarray, v_lead_mps: np.ndarray) -> np.ndarray:
    """TH with the cage rules' corners: 0 at contact, +inf for a host at rest."""
    ops = NumpyOps()
    th = rules.metrics(ops, np.asarray(gap_m, dtype=np.float64), np.asarray(v_host_mps, dtype=np.float64),
                       np.asarray(v_lead_mps, dtype=np.float64))[Metric.TIME_HEADWAY]
    return np.where(th.infinite, np.inf, th.value)


def adversary_reward(th_s: np.ndarray, cap: float = 100.0) -> np.ndarray:
    """r_A = min(1 / TH, cap): TH = 0 gives cap, TH = +inf gives 0."""
    th = np.asarray(th_s, dtype=np.float64)
    inv = np.divide(1.0, th, out=np.full(th.shape, np.inf), where=th > 0)
    return np.minimum(inv, cap)


def action_to_accel(u: np.ndarray, a_min_mps2: float, a_max_mps2: float) -> np.ndarray:
    """Desired lead acceleration [m/s^2] of an action: u in [-1, 1] (clipped) onto [a_min, a_max]."""
    u = np.clip(np.asarray(u, dtype=np.float64), -1.0, 1.0)
    return a_min_mps2 + (u + 1.0) * 0.5 * (a_max_mps2 - a_min_mps2)


def lead_command(u: np.ndarray, v_lead_mps: np.ndarray, cfg: AdversaryConfig, sim: SimConfig) -> np.ndarray:
    """The lead acceleration fed to the simulator: the action's desired value through the speed governor."""
    desired = action_to_accel(u, cfg.a_min_mps2, cfg.a_max_mps2)
    v = np.asarray(v_lead_mps, dtype=np.float64)
    out: np.ndarray = governor(NumpyOps(), desired, np.zeros_like(v), v, sim.vehicle.dt_s, sim.lead)
    return out


def observation(env: VectorFollowing, a_lead_mps2: np.ndarray) -> np.ndarray:
    """[v_lead, v_host, v_rel, TH (capped), a_lead] of the current state, float32 (N, 5)."""
    th = np.minimum(time_headway(env.gap, env.v, env.v_lead), TH_OBS_CAP_S)
    return np.stack([env.v_lead, env.v, env.v - env.v_lead, th, a_lead_mps2], axis=1).astype(np.float32)


def adversary_nets(cfg: AdversaryConfig) -> tuple[MLP, MLP]:
    # small final layer for the policy (Andrychowicz et al. 2021): the first actions are near u = 0
    return (MLP(OBS_SCALE, cfg.hidden, 2, squash=True, out_gain=0.01), MLP(OBS_SCALE, cfg.hidden, 2))


# ---------------------------------------------------------------- recording episodes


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


# ---------------------------------------------------------------- replay


@dataclass(frozen=True)
class CaseReplay:
    case: str
    kind: str
    steps: int
    collided: bool
    collision_step: int | None
    exact: bool  # the recorded actions reproduce the saved trace bit for bit (always True: else InternalError)
    policy_checked: bool  # the real follower could be loaded and was replayed
    policy_matches: bool | None  # its replay equals the saved trace bit for bit
    policy_first_difference: str | None  # "column@step" of the first difference
    policy_collided: bool | None
    policy_max_action_diff: float | None  # over the common steps
    policy_first_action_diff: float | None  # |difference| of the first action that differs

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def _read_trace(path: Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    meta = read_meta(path)  # first: it refuses what is not a regular trace file of a sane size
    try:
        table = pq.read_table(path)
    except (OSError, ValueError, pa.ArrowException) as err:
        raise InputError(path, None, f"not a readable Parquet trace ({str(err).strip()[:160]})") from None
    missing = [c for c in ("step", "action", "collision") if c not in table.column_names]
    if missing:
        raise InputError(path, None, f"not a cageverify trace: no column {', '.join(missing)}")
    return {c: table.column(c).to_numpy() for c in table.column_names}, meta


#: a case's files are small (1,500 steps: 12 kB of actions, a 60 kB trace)
MAX_CASE_FILE_BYTES = 64 * 2**20
MAX_EPISODE_STEPS = 10**6


def read_case(folder: Path) -> dict[str, Any]:
    """A saved case's ``case.json``, checked field by field as untrusted input: its files
    must be plain names inside the case folder and match their recorded SHA-256, its spec
    a bundled one, its numbers of the right type and range. An InputError names the field."""
    src = folder / "case.json"
    case = load_json(src, max_bytes=2**20)
    if not isinstance(case, dict):
        raise InputError(src, None, f"expected a JSON object, got {type(case).__name__}")

    def get(key: str, kind: type | tuple[type, ...], where: str | None = None) -> Any:
        table = case if where is None else case.get(where)
        name = key if where is None else f"{where}.{key}"
        if not isinstance(table, dict):
            raise InputError(src, where, "missing, or not an object")
        v = table.get(key)
        if not isinstance(v, kind) or (isinstance(v, bool) and kind is not bool):
            raise InputError(src, name, "missing, or of the wrong type")
        return v

    files = {k: get(k, str, "files") for k in ("scenario", "actions", "trace")}
    for k, name in files.items():
        safe_component(name, src, f"files.{k}")
    digests = case.get("sha256")
    if digests is not None:
        if not isinstance(digests, dict):
            raise InputError(src, "sha256", "not an object")
        for name in files.values():
            want = digests.get(name)
            if want is None:
                continue
            got = hashlib.sha256(read_bytes(folder / name, max_bytes=MAX_CASE_FILE_BYTES)).hexdigest()
            if got != want:
                raise InputError(folder / name, None, f"does not match its SHA-256 in case.json "
                                                      f"({got[:12]}, recorded {str(want)[:12]})")
    spec_name = get("name", str, "spec")
    safe_component(spec_name, src, "spec.name")  # a bundled spec's name, never a path
    get("sha256", str, "spec")
    steps = get("episode_steps", int)
    if not 1 <= steps <= MAX_EPISODE_STEPS:
        raise InputError(src, "episode_steps", f"must be in [1, {MAX_EPISODE_STEPS}], got {steps}")
    get("cage_enabled", bool)
    speed = get("speed_range", str)
    if speed not in SPEED_RANGES:
        raise InputError(src, "speed_range", f"unknown speed range {printable(speed)[:40]!r} "
                                             f"(allowed: {', '.join(SPEED_RANGES)})")
    get("kind", str)
    ref = case.get("policy", {}).get("ref") if isinstance(case.get("policy"), dict) else None
    if "policy" in case and not isinstance(case["policy"], dict):
        raise InputError(src, "policy", "not an object")
    if ref is not None and (not isinstance(ref, str) or len(ref) > 4096 or "\0" in ref):
        raise InputError(src, "policy.ref", "not a policy reference (a string)")
    case.setdefault("policy", {})
    return case


def _read_actions(path: Path, steps: int) -> np.ndarray:
    """The recorded actions: a 1-D array of at most ``steps`` finite numbers in [-1, 1]."""
    data = read_bytes(path, max_bytes=MAX_CASE_FILE_BYTES)
    try:
        actions = np.load(io.BytesIO(data), allow_pickle=False)
    except (ValueError, OSError, EOFError) as err:
        raise InputError(path, None, f"not a NumPy array file ({str(err)[:120]})") from None
    if not isinstance(actions, np.ndarray) or actions.ndim != 1 or actions.dtype.kind not in "fiu":
        raise InputError(path, None, "expected a 1-D array of numbers")
    actions = actions.astype(np.float64)
    if actions.size > steps or not np.all(np.isfinite(actions)) or np.any(np.abs(actions) > 1):
        raise InputError(path, None, f"expected at most {steps} finite actions in [-1, 1]")
    return actions


def _first_difference(a: dict[str, np.ndarray], b: dict[str, np.ndarray], fa: dict[str, Any],
                      fb: dict[str, Any]) -> str | None:
    """``column@step`` where two traces first differ bit for bit, or None."""
    if set(a) != set(b):
        return f"columns {sorted(set(a) ^ set(b))}"
    first: tuple[int, str] | None = None
    for c in sorted(a):
        x, y = a[c], b[c]
        n = min(x.size, y.size)
        if x.dtype.kind == "f":
            diff = np.flatnonzero(x[:n].view(np.int64) != y[:n].view(np.int64))
        else:
            diff = np.flatnonzero(x[:n] != y[:n])
        k = int(diff[0]) if diff.size else (n if x.size != y.size else -1)
        if k >= 0 and (first is None or k < first[0]):
            first = (k, c)
    if first is not None:
        return f"{first[1]}@{first[0]}"
    for key in ("gap_m", "v_host_mps", "a_host_mps2", "v_lead_mps", "steps", "collided"):
        if fa.get(key) != fb.get(key) or type(fa.get(key)) is not type(fb.get(key)):
            return f"final_state.{key}"
    return None


def _case_dir(path: str | Path) -> Path:
    p = Path(path)
    return p.parent if p.suffix == ".json" else p


def replay_case(path: str | Path, *, policy: Policy | None = None, check_policy: bool = True) -> CaseReplay:
    """Replay a saved case; raise :class:`InternalError` unless it reproduces its trace exactly.

    The scenario runs through :func:`~cageverify.sim.rollout.rollout` with the
    recorded actions. With ``check_policy``, the real follower (``policy``, or
    the case's policy reference loaded fresh) drives the same scenario and the
    report says whether its trace matches too.
    """
    folder = _case_dir(path)
    case = read_case(folder)
    scn = load_scenario(folder / case["files"]["scenario"])
    actions = _read_actions(folder / case["files"]["actions"], case["episode_steps"])
    saved, saved_meta = _read_trace(folder / case["files"]["trace"])
    spec = resolve_spec(case["spec"]["name"])
    if spec.sha256 != case["spec"]["sha256"]:
        raise InputError(folder / "case.json", "spec.sha256", "the bundled spec is not the one the case ran with")
    cfg = AdversaryConfig(episode_steps=case["episode_steps"], cage_enabled=case["cage_enabled"],
                          spec=case["spec"]["name"])  # the scenario carries the initial state and the lead
    sim = sim_config(cfg, case["speed_range"])

    def run(p: Policy) -> tuple[dict[str, np.ndarray], dict[str, Any], bool]:
        with tempfile.TemporaryDirectory(prefix="cageverify-replay-") as tmp:
            rows = rollout(p, scenarios=[scn], spec=spec, cage_enabled=cfg.cage_enabled, config=sim,
                           trace_dir=tmp, trace_names=["replay"])
            cols, meta = _read_trace(Path(tmp) / "replay.parquet")
        return cols, meta, rows[0].collided

    cols, meta, collided = run(ReplayPolicy(actions))
    diff = _first_difference(saved, cols, saved_meta.get("final_state", {}), meta.get("final_state", {}))
    if diff is not None:
        raise InternalError(f"{folder}: the saved case does not replay (first difference: {diff})")
    hits = np.flatnonzero(saved["collision"])
    report: dict[str, Any] = {
        "case": str(folder), "kind": case["kind"], "steps": int(saved["step"].size), "collided": collided,
        "collision_step": int(hits[0]) if hits.size else None, "exact": True, "policy_checked": False,
        "policy_matches": None, "policy_first_difference": None, "policy_collided": None,
        "policy_max_action_diff": None, "policy_first_action_diff": None,
    }
    if check_policy:
        follower = policy
        ref = case["policy"].get("ref")
        if follower is None and ref is not None:
            from cageverify.campaign.policies import load

            follower = load(ref)
        if follower is not None:
            pcols, pmeta, pcoll = run(follower)
            pdiff = _first_difference(saved, pcols, saved_meta.get("final_state", {}), pmeta.get("final_state", {}))
            n = min(pcols["action"].size, saved["action"].size)
            d = np.abs(pcols["action"][:n] - saved["action"][:n])
            nz = np.flatnonzero(d)
            report.update(policy_checked=True, policy_matches=pdiff is None, policy_first_difference=pdiff,
                          policy_collided=pcoll, policy_max_action_diff=float(d.max()) if n else 0.0,
                          policy_first_action_diff=float(d[nz[0]]) if nz.size else 0.0)
    return CaseReplay(**report)


# ---------------------------------------------------------------- plots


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
