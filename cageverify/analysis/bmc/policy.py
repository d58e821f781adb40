"""One query with a learned policy in the loop instead of the adversary.

:func:`bmc_policy` asks whether the caged (or uncaged) loop *with this policy driving*
can collide from a cell, the lead still an adversary: the zonotope reachability with
the policy's network over the traced observation (docs/reachability.md) for a proof,
the cross-entropy search over the start state and the lead's sequence with the policy
in the simulator for a refutation. Every refutation replays twice: its recorded
actions through the simulator (certified in exact arithmetic like every
counterexample), and the policy itself driving the same scenario, which must collide
too. The adversarial methods (falsifier, random search, paving, z3) are not used: their
counterexamples are not the policy's behaviour.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from cageverify.analysis.bmc.cem import cem_search
from cageverify.analysis.bmc.counterexample import replay, write_counterexample
from cageverify.analysis.bmc.pipeline import BmcResult
from cageverify.analysis.interval import Interval
from cageverify.analysis.query import (
    INPUTS,
    BmcConfig,
    BmcInputError,
    InitialBox,
    LeadBounds,
    budget_json,
    check_friction,
    query_seed,
)
from cageverify.analysis.reach import network, onnx_net
from cageverify.analysis.reach import prove as reach
from cageverify.analysis.reach.zonotope import PolicyInLoop
from cageverify.analysis.step_graph import trace_observation, trace_step
from cageverify.prover.engine import ProofVerdict
from cageverify.sim.dynamics import VehicleParams
from cageverify.sim.loop import RewardParams
from cageverify.spec import CageSpec


def load_loop_policy(path: str | Path) -> Any:
    """A policy to put in the loop, as ``evaluate`` takes it: a shipped policy folder (or its
    policy.json), or an ONNX controller (its card, or the .onnx with the card beside it).
    A network the loop's proofs cannot bound is refused here, in one line naming the file."""
    p = Path(path)
    if p.suffix in (".toml", ".onnx"):
        from cageverify.onnx_policy import load_onnx_policy

        loaded: Any = load_onnx_policy(p)
    elif p.is_dir() or p.name == "policy.json":
        from cageverify.train.export import load_policy

        loaded = load_policy(p)
        p = p / "policy.json" if p.is_dir() else p
    else:
        raise BmcInputError(p, None, "not a policy folder, policy.json, ONNX card (.toml) or .onnx file")
    loop_network(loaded, p)
    return loaded


def loop_network(policy: Any, source: str | Path | None = None) -> network.FeedForward:
    """The network of a loaded policy, bounded in the loop: a shipped actor's layers, or an
    ONNX controller's graph with its card's mappings (:func:`onnx_net.from_onnx`)."""
    from cageverify.onnx_policy import OnnxPolicy

    if isinstance(policy, OnnxPolicy):
        return onnx_net.from_onnx(policy)
    return network.from_policy(policy, source)


def policy_name(policy: Any) -> str:
    """The name a policy's card gives it (a shipped policy's policy.json, an ONNX card)."""
    card = policy.card
    name = card.get("name") if isinstance(card, dict) else (card.name or Path(card.model_path).stem)
    return str(name or "policy")


def bmc_policy(spec: CageSpec, box: InitialBox, friction: object, policy: Any, *, cage: bool = True,
               lead: LeadBounds | None = None, params: VehicleParams | None = None, config: BmcConfig | None = None,
               replay_dir: str | Path | None = None) -> BmcResult:
    """Is a collision reachable within ``config.horizon_steps`` with ``policy`` (a loaded
    shipped policy or ONNX controller, :func:`load_loop_policy`) driving? Raises
    :class:`~cageverify.analysis.reach.network.NetworkError` for a network it cannot bound."""
    from cageverify.sim.rollout import rollout
    from cageverify.sim.vector import SimConfig

    start = time.perf_counter()
    cfg = config or BmcConfig()
    lb = lead or LeadBounds()
    p = params or VehicleParams()
    mu = check_friction(friction)
    n = cfg.horizon_steps
    net = loop_network(policy)
    loop = PolicyInLoop(net, trace_observation(RewardParams().th_cap_s))
    graph = trace_step(spec, mu, p, cage=cage)
    inputs = {"action": Interval(-1.0, 1.0), "a_lead": Interval.span(lb.a_min_mps2, lb.a_max_mps2)}
    assert set(inputs) == set(INPUTS)
    card = {"name": policy_name(policy), "weights_sha256": policy.fingerprint()}
    work: dict[str, int] = {}
    stats: dict[str, Any] = {}

    def done(verdict: ProofVerdict, *, proved: int, method: str, reason: str | None = None,
             cex: Any = None, rep: Any = None) -> BmcResult:
        return BmcResult(verdict, n, proved, cex, rep, reason, method, time.perf_counter() - start, box, mu, lb,
                         p.dt_s, stats=stats, budget=budget_json(cfg), work=dict(work), policy=card, cage=cage)

    k = 0
    if cfg.zonotope_runs > 0:
        zp = reach.prove(graph, box, inputs, n, generators=cfg.zonotope_generators, cells=cfg.zonotope_runs,
                         policy=loop)
        work["zonotope_runs"] = zp.runs
        stats["zonotope"] = zp.to_json()
        if zp.proved:
            return done(ProofVerdict.PROVED, proved=n, method="zonotope")
        k = zp.proved_steps
    if cfg.falsify and cfg.cem_rounds > 0:
        got = cem_search(spec, box, mu, cfg, seed=query_seed(spec, box, mu, lb), lead=lb, params=p, policy=policy,
                         cage=cage)
        work["cem_candidates"] = got.candidates
        cex = got.counterexample
        if cex is not None:
            if replay_dir is not None:
                write_counterexample(cex, replay_dir)
            rep = replay(spec, cex, params=p, trace_dir=replay_dir, cage=cage)
            policy.reset()
            again = rollout(policy, scenarios=[cex.scenario()], spec=spec, cage_enabled=cage,
                            config=SimConfig(vehicle=p))[0]
            stats["policy_replay"] = {"collided": again.collided, "steps": again.steps,
                                      "min_gap_m": round(float(again.min_gap_m), 6)}
            if rep.verdict is ProofVerdict.REFUTED and again.collided:
                return done(ProofVerdict.REFUTED, proved=0, method="cem", cex=cex, rep=rep)
            return done(ProofVerdict.ERROR, proved=0, method="cem", cex=cex, rep=rep,
                        reason=("the policy's collision does not replay: " + (rep.reason or "")
                                + ("" if again.collided else " (the policy itself does not collide)")))
    reason = f"zonotope: {stats['zonotope']['reason']}" if "zonotope" in stats else "no proof tried"
    return done(ProofVerdict.UNKNOWN, proved=k, method="none",
                reason=f"{reason}; the cross-entropy search with the policy driving found no collision")


__all__ = ["bmc_policy", "load_loop_policy", "loop_network", "policy_name"]
