"""One BMC query decided: falsifiers, intervals, zonotopes, random and cross-entropy search, paving, then z3.

:func:`bmc` runs the methods cheapest first (docs/closed_loop.md, "How a query is
decided") and returns a :class:`BmcResult`: the verdict, the steps proved, the
counterexample and its replay, the budgets and the work spent. :func:`render_result`
writes one as text.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from cageverify.analysis import paving
from cageverify.analysis.bmc.cem import cem_search
from cageverify.analysis.bmc.counterexample import (
    Counterexample,
    CounterexampleReplay,
    replay,
    write_counterexample,
)
from cageverify.analysis.bmc.encoding import TransitionSystem
from cageverify.analysis.bmc.falsifiers import falsify, search_falsify
from cageverify.analysis.bmc.gradient import GradientBudget, gradient_falsify
from cageverify.analysis.bmc.unrolling import counterexample_from_model, decide
from cageverify.analysis.enclosure import interval_step
from cageverify.analysis.query import (
    GRADIENT_STARTS,
    INPUTS,
    STATE,
    BmcConfig,
    InitialBox,
    LeadBounds,
    budget_json,
    check_friction,
    query_seed,
)
from cageverify.analysis.reach import prove as reach
from cageverify.analysis.z3work import GUARD_REASON
from cageverify.prover.engine import ProofVerdict
from cageverify.sim.dynamics import VehicleParams
from cageverify.spec import CageSpec


@dataclass(frozen=True)
class BmcResult:
    """The answer to one BMC query, with what exactly it covers."""

    verdict: ProofVerdict
    horizon_steps: int
    proved_steps: int  # no collision at steps 1..proved_steps is proved (= horizon_steps when PROVED)
    counterexample: Counterexample | None
    replay: CounterexampleReplay | None
    reason: str | None
    method: str  # "intervals", "falsifier", "z3", or "none"
    seconds: float
    box: InitialBox
    friction: Fraction
    lead: LeadBounds
    dt_s: Fraction
    stopped_at_horizon: bool | None = None
    stats: Mapping[str, Any] = field(default_factory=dict)
    #: False when the wall-clock guard cut the verdict short: another run may answer otherwise
    reproducible: bool = True
    budget: Mapping[str, Any] = field(default_factory=dict)  # the work budgets it ran under
    work: Mapping[str, int] = field(default_factory=dict)  # the work it spent (boxes, z3 units)
    #: the learned policy in the loop (its card's name and weights digest), None: any action
    policy: Mapping[str, str] | None = None
    cage: bool = True  # whether the cage was on

    @property
    def refutation_model(self) -> str | None:
        """For a refutation: "exact" when the exact real-arithmetic model (the one proofs are
        about) is certified to collide too, "float64" when only the simulator is known to."""
        if self.verdict is not ProofVerdict.REFUTED:
            return None
        return "exact" if self.replay is not None and self.replay.certified is True else "float64"

    @property
    def label(self) -> str:
        """The verdict as shown: a refutation names its model unless it is the exact one."""
        if self.refutation_model == "float64":
            return "refuted (float64 only)"
        return self.verdict.value

    @property
    def statement(self) -> str:
        """What the verdict says, precisely."""
        n, t = self.horizon_steps, float(self.horizon_steps * self.dt_s)
        scope = ("every initial state in the box" if not self.box.is_point else "the initial state")
        lead = (f"every lead acceleration sequence in [{self.lead.a_min_mps2}, {self.lead.a_max_mps2}]^{n} m/s^2 "
                f"(friction-capped), mu = {self.friction}")
        cage = "" if self.cage else " with the cage off"
        if self.policy is None:
            adv = f"every action sequence in [-1, 1]^{n} and {lead}{cage}"
        else:
            adv = (f"the policy {self.policy['name']} driving (its network in exact arithmetic){cage} and "
                   f"{lead}")
        if self.verdict is ProofVerdict.PROVED:
            tail = (" Both vehicles are also proved stopped at step N." if self.stopped_at_horizon
                    else " Nothing is claimed past step N.")
            return (f"proved: for {scope}, {adv}, the exact real-arithmetic model keeps gap > 0 "
                    f"at every step 1..{n} (t <= {t:g} s).{tail}")
        if self.verdict is ProofVerdict.REFUTED:
            cex = self.counterexample
            assert cex is not None
            who = "adversary sequences" if self.policy is None else \
                f"a lead sequence that, with the policy {self.policy['name']} driving (its actions replayed),"
            if self.refutation_model == "exact":
                return (f"refuted: a state in the box and {who} collide after {cex.steps} steps, "
                        f"in the float64 simulator and (certified) in the exact real-arithmetic model.")
            return (f"refuted in the float64 simulator only: a state in the box and {who} "
                    f"collide there after {cex.steps} steps; whether the exact real-arithmetic model (the one "
                    f"proofs are about) collides too is undecided.")
        if self.verdict is ProofVerdict.UNKNOWN:
            return f"unknown: no collision at steps 1..{self.proved_steps} is proved; {self.reason}"
        return f"error: {self.reason}"

    def to_json(self) -> dict[str, Any]:
        return {
            "verdict": self.verdict.value, "horizon_steps": self.horizon_steps, "proved_steps": self.proved_steps,
            "dt_s": str(self.dt_s), "friction": str(self.friction),
            "lead": {"a_min_mps2": str(self.lead.a_min_mps2), "a_max_mps2": str(self.lead.a_max_mps2)},
            "box": self.box.to_json(), "method": self.method, "reason": self.reason,
            "seconds": round(self.seconds, 4), "stopped_at_horizon": self.stopped_at_horizon,
            "refutation_model": self.refutation_model, "reproducible": self.reproducible,
            "budget": dict(self.budget), "work": dict(self.work),
            "policy": None if self.policy is None else dict(self.policy), "cage": self.cage,
            "statement": self.statement, "stats": dict(self.stats),
            "counterexample": None if self.counterexample is None else self.counterexample.to_json(),
            "replay": None if self.replay is None else self.replay.to_json(),
        }


def interval_proof(ts: TransitionSystem) -> int:
    """Steps 1..k proved collision-free by interval arithmetic alone (k returned)."""
    st = dict(ts.enclosures[0])
    ins = [ts.input_enclosure[u] for u in INPUTS]
    for k in range(ts.config.horizon_steps):
        st, _ = interval_step(ts.graph, [st[s] for s in STATE] + ins)
        if not st["gap"].lo > 0:
            return k
    return ts.config.horizon_steps


def bmc(spec: CageSpec, box: InitialBox, friction: object, *, lead: LeadBounds | None = None,
        params: VehicleParams | None = None, config: BmcConfig | None = None,
        replay_dir: str | Path | None = None) -> BmcResult:
    """Is a collision reachable within ``config.horizon_steps``? (docs/closed_loop.md).

    Intervals first (a proof if they suffice), then the falsifier, then z3 on the
    relaxed unrolling. Every counterexample is replayed through the simulator;
    with ``replay_dir`` it is written there (scenario.toml, actions.npy,
    counterexample.json, the replay's trace).
    """
    start = time.perf_counter()
    cfg = config or BmcConfig()
    lb = lead or LeadBounds()
    p = params or VehicleParams()
    mu = check_friction(friction)
    guard = None if cfg.guard_s is None else start + cfg.guard_s
    ts = TransitionSystem(spec, box, mu, lead=lb, params=p, config=cfg)
    n = cfg.horizon_steps
    base = {"box": box, "friction": mu, "lead": lb, "dt_s": p.dt_s, "horizon_steps": n}
    work: dict[str, int] = {}
    zono_stats: dict[str, Any] = {}

    def done(verdict: ProofVerdict, *, proved: int, method: str, cex: Counterexample | None = None,
             rep: CounterexampleReplay | None = None, reason: str | None = None, stopped: bool | None = None,
             extra: Mapping[str, Any] | None = None, guard_hit: bool = False) -> BmcResult:
        stats = {**ts.encoder.stats.to_json(), **zono_stats, **(extra or {})}
        return BmcResult(verdict, proved_steps=proved, counterexample=cex, replay=rep, reason=reason,
                         method=method, seconds=time.perf_counter() - start, stopped_at_horizon=stopped,
                         stats=stats, reproducible=not guard_hit, budget=budget_json(cfg), work=dict(work),
                         **base)  # type: ignore[arg-type]

    def replayed(cex: Counterexample) -> CounterexampleReplay:
        if replay_dir is not None:
            write_counterexample(cex, replay_dir)
        return replay(spec, cex, params=p, trace_dir=replay_dir)

    if cfg.falsify:  # cheapest first: an under-approximation, it may only refute
        cex = falsify(spec, box, mu, lead=lb, params=p, horizon_steps=n)
        if cex is not None:
            rep = replayed(cex)
            if rep.verdict is ProofVerdict.REFUTED:
                return done(ProofVerdict.REFUTED, proved=0, method="falsifier", cex=cex, rep=rep)
            return done(ProofVerdict.ERROR, proved=0, method="falsifier", cex=cex, rep=rep,
                        reason=f"the falsifier's collision does not replay: {rep.reason}")
    k_iv = interval_proof(ts) if cfg.use_intervals else 0
    if k_iv >= n:
        return done(ProofVerdict.PROVED, proved=n, method="intervals", stopped=False if lb.a_max_mps2 > 0 else None)
    zono_note = ""
    zono_runs = 0

    def zonotope(cells: int) -> BmcResult | None:
        nonlocal k_iv, zono_note, zono_runs
        zp = reach.prove(ts.graph, box, ts.input_enclosure, n, generators=cfg.zonotope_generators, cells=cells)
        zono_runs += zp.runs
        work["zonotope_runs"] = zono_runs
        zono_stats["zonotope"] = zp.to_json()
        if zp.proved:
            return done(ProofVerdict.PROVED, proved=n, method="zonotope", stopped=False if lb.a_max_mps2 > 0 else None)
        k_iv = max(k_iv, zp.proved_steps)
        zono_note = f"; zonotope: {zp.reason}"
        return None

    if cfg.zonotope_runs > 0:  # one run, relational and cheap: before the searches
        got_z = zonotope(1)
        if got_z is not None:
            return got_z
    if cfg.falsify and cfg.search_candidates > 0:
        cex = search_falsify(spec, box, mu, lead=lb, params=p, horizon_steps=n, candidates=cfg.search_candidates,
                             seed=query_seed(spec, box, mu, lb))
        if cex is not None:
            rep = replayed(cex)
            if rep.verdict is ProofVerdict.REFUTED:
                return done(ProofVerdict.REFUTED, proved=0, method="search", cex=cex, rep=rep)
            return done(ProofVerdict.ERROR, proved=0, method="search", cex=cex, rep=rep,
                        reason=f"the random search's collision does not replay: {rep.reason}")
    if cfg.falsify and cfg.cem_rounds > 0:  # an optimising search where the random one found nothing
        got = cem_search(spec, box, mu, cfg, seed=query_seed(spec, box, mu, lb), lead=lb, params=p)
        work["cem_candidates"] = got.candidates
        if got.counterexample is not None:
            rep = replayed(got.counterexample)
            if rep.verdict is ProofVerdict.REFUTED:
                return done(ProofVerdict.REFUTED, proved=0, method="cem", cex=got.counterexample, rep=rep)
            return done(ProofVerdict.ERROR, proved=0, method="cem", cex=got.counterexample, rep=rep,
                        reason=f"the cross-entropy search's collision does not replay: {rep.reason}")
        if cfg.gradient_steps > 0 and got.elite:  # descend from the search's best candidates
            gd = gradient_falsify(spec, box, mu, got.elite, lead=lb, params=p,
                                  budget=GradientBudget(starts=GRADIENT_STARTS, steps=cfg.gradient_steps))
            work["gradient_rollouts"] = gd.rollouts
            if gd.counterexample is not None:
                rep = replayed(gd.counterexample)
                if rep.verdict is ProofVerdict.REFUTED:
                    return done(ProofVerdict.REFUTED, proved=0, method="gradient", cex=gd.counterexample, rep=rep)
                return done(ProofVerdict.ERROR, proved=0, method="gradient", cex=gd.counterexample, rep=rep,
                            reason=f"the gradient search's collision does not replay: {rep.reason}")
    if cfg.zonotope_runs > 1 and not box.is_point:  # the cell refined, after the searches found nothing
        got_z = zonotope(cfg.zonotope_runs - 1)
        if got_z is not None:
            return got_z
    paving_note = ""
    if cfg.paving_budget > 0:
        pav = paving.prove(ts.graph, box, ts.input_enclosure, n, budget=cfg.paving_budget, guard_deadline=guard)
        work["paving_boxes"] = pav.evaluations
        extra_pav = {"paving": pav.to_json()}
        if pav.proved:
            return done(ProofVerdict.PROVED, proved=n, method="paving", stopped=False if lb.a_max_mps2 > 0 else None,
                        extra=extra_pav)
        if pav.guard_hit:  # what the paving would have proved with more time is not known
            return done(ProofVerdict.UNKNOWN, proved=max(k_iv, pav.proved_steps), method="paving", extra=extra_pav,
                        reason=f"{GUARD_REASON} ({cfg.guard_s:g} s) during the paving", guard_hit=True)
        k_iv = max(k_iv, pav.proved_steps)
        paving_note = f"; paving: {pav.reason}"
    paving_note = zono_note + paving_note
    if not cfg.use_z3:
        return done(ProofVerdict.UNKNOWN, proved=k_iv, method="none",
                    reason=f"z3 not run; intervals, zonotopes and paving prove {k_iv} steps, the falsifiers found nothing"
                           f"{paving_note}")
    out = decide(ts, guard_deadline=guard, proved_upto=k_iv)
    work["z3_rlimit"] = out.rlimit_used
    if out.kind == "proved":
        return done(ProofVerdict.PROVED, proved=n, method="z3", stopped=out.stopped)
    if out.kind == "unknown":
        both = max(out.depth, k_iv)
        return done(ProofVerdict.UNKNOWN, proved=both, method="z3", guard_hit=out.guard_hit,
                    reason=f"{out.reason} (collision-free proved for {both} steps: z3 {out.depth}, "
                           f"intervals, zonotopes and paving {k_iv}){paving_note}")
    assert out.model is not None
    cex = counterexample_from_model(ts, out.model, out.hit)
    rep = replayed(cex)
    if rep.verdict is ProofVerdict.REFUTED:
        return done(ProofVerdict.REFUTED, proved=out.depth, method="z3", cex=cex, rep=rep,
                    extra={"margin_m": str(out.margin)})
    if rep.collided:  # collides in float64 but the exact model provably not: a contradiction
        return done(ProofVerdict.ERROR, proved=out.depth, method="z3", cex=cex, rep=rep, reason=rep.reason)
    return done(ProofVerdict.UNKNOWN, proved=max(out.depth, k_iv), method="z3", cex=cex, rep=rep,
                reason=(f"the over-approximation collides at step {out.hit} (gap <= -{out.margin} m) "
                        f"but the candidate does not replay (smallest simulated gap {rep.min_gap_m:.4g} m): "
                        f"spurious, a relaxation artefact"))


def render_result(result: BmcResult) -> str:
    """One BMC result as plain text (the CLI renders it; library code never prints)."""
    b = result.box.to_json()
    gap = f"TH {b['time_headway_s']} s" if b["gap_m"] is None else f"gap {b['gap_m']} m"
    lines = [f"verdict: {result.label} (via {result.method}, {result.seconds:.2f} s"
             + ("" if result.reproducible else "; cut short by the wall-clock guard: NOT reproducible") + ")",
             f"box: v_host {b['v_host_mps']} m/s, {gap}, closing {b['closing_mps']} m/s, "
             f"a_host {b['a_host_mps2']} m/s^2; mu {result.friction}; lead in "
             f"[{result.lead.a_min_mps2}, {result.lead.a_max_mps2}] m/s^2",
             result.statement,
             "budgets: " + ", ".join(f"{k} {v}" for k, v in result.budget.items() if v is not None)
             + "; work spent: " + (", ".join(f"{k} {v}" for k, v in result.work.items()) or "none")]
    zono = result.stats.get("zonotope")
    if isinstance(zono, dict) and not zono.get("proved") and zono.get("proved_cell_count"):
        biggest = zono["proved_cells"][0]
        dims = ", ".join(f"{k} {v[0]}..{v[1]}" for k, v in biggest.items() if v is not None and v[0] != v[1])
        lines.append(f"zonotope: {zono['proved_cell_count']} sub-cells proved over all {result.horizon_steps} steps, "
                     f"{zono['open_cell_count']} open; the largest proved: {dims or 'a point'}")
    cex = result.counterexample
    if cex is not None:
        lines.append(f"counterexample ({cex.source}): start gap {cex.gap_m:.6g} m, v_host {cex.v_host_mps:.6g} m/s, "
                     f"v_lead {cex.v_lead_mps:.6g} m/s, a_host {cex.a_host_mps2:.6g} m/s^2; collides after "
                     f"{cex.steps} steps ({cex.steps * cex.dt_s:.2f} s)")
        acts, leads = np.asarray(cex.actions), np.asarray(cex.lead_accels_mps2)
        lines.append(f"  policy actions: min {acts.min():.3g}, mean {acts.mean():.3g}, max {acts.max():.3g}; "
                     f"lead accelerations: min {leads.min():.3g}, mean {leads.mean():.3g}, max {leads.max():.3g} m/s^2")
    if result.replay is not None:
        r = result.replay
        lines.append(f"replay: {'collides' if r.collided else 'no collision'}"
                     + (f" at step {r.collision_step}" if r.collision_step else "")
                     + f", exact-model collision certified: {r.certified}"
                     + (f", trace {r.trace}" if r.trace else ""))
    return "\n".join(lines) + "\n"
