"""The incremental z3 unrolling of a transition system, and counterexamples from its models.

:func:`decide` asserts ``trans(k)`` step after step and, every ``check_every`` steps,
asks inside push/pop for a collision in the new window (first with the margin, then
at gap <= 0), all checks under one work budget; a sat model becomes a candidate
counterexample (:func:`counterexample_from_model`), which must replay.
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction

import z3

from cageverify.analysis.bmc.counterexample import Counterexample, box_state_floats, float_within
from cageverify.analysis.bmc.encoding import TransitionSystem, symbol_at
from cageverify.analysis.query import STATE
from cageverify.analysis.z3work import BudgetedSolver, model_fraction


@dataclass
class UnrollOutcome:
    kind: str  # "proved", "sat", "unknown"
    depth: int  # proved up to this depth (steps 1..depth)
    model: z3.ModelRef | None = None
    hit: int = 0  # the colliding step of a model
    margin: Fraction = Fraction(0)
    reason: str | None = None
    stopped: bool | None = None
    guard_hit: bool = False  # the wall-clock guard cut it short (not reproducible)
    rlimit_used: int = 0  # z3 resource units spent


def decide(ts: TransitionSystem, *, guard_deadline: float | None = None, proved_upto: int = 0) -> UnrollOutcome:
    """Unroll incrementally; every ``check_every`` steps ask, inside push/pop, for a
    collision in the new window, first with the margin, then at gap <= 0. Steps
    1..``proved_upto`` are already proved collision-free (by intervals or paving):
    their windows are not asked, and their gap > 0 is asserted as a fact. All checks
    share ``config.z3_rlimit`` units, in a solver of their own context (BudgetedSolver)."""
    cfg = ts.config
    n_steps = cfg.horizon_steps
    s = BudgetedSolver(cfg.z3_rlimit, guard_deadline=guard_deadline)
    s.add(*ts.init())
    last = 0
    margins = [cfg.margin_m] + ([Fraction(0)] if cfg.margin_m > 0 else [])
    for k in range(n_steps):
        s.add(*ts.trans(k))
        depth = k + 1
        if depth % cfg.check_every and depth != n_steps:
            continue
        window = range(last + 1, depth + 1)
        if depth <= proved_upto:
            s.add(*[symbol_at("gap", j) > 0 for j in window])
            last = depth
            continue
        if all(ts.enclosures[j]["gap"].lo > 0 for j in window):
            last = depth  # intervals alone prove these steps collision-free
            continue
        for margin in margins:
            s.push()
            s.add(z3.Or(*[ts.bad(j, margin) for j in window]))
            r = s.check()
            if r == z3.sat:
                m = s.model()
                hit = next(j for j in window if model_fraction(m, symbol_at("gap", j)) <= -margin)
                s.pop()
                return UnrollOutcome("sat", last, model=m, hit=hit, margin=margin, rlimit_used=s.used)
            s.pop()
            if r == z3.unknown:
                return UnrollOutcome("unknown", last, reason=f"{s.reason} after proving {last} steps",
                                guard_hit=s.guard_hit, rlimit_used=s.used)
        s.add(*[symbol_at("gap", j) > 0 for j in window])  # proved: keep as facts
        last = depth
    stopped: bool | None = False
    if ts.lead.a_max_mps2 <= 0:
        s.push()
        s.add(z3.Or(symbol_at("v", n_steps) > 0, symbol_at("v_lead", n_steps) > 0))
        r = s.check()
        stopped = True if r == z3.unsat else (False if r == z3.sat else None)
        s.pop()
    # a guard that cut the (optional) stopped check short leaves the proof itself intact
    return UnrollOutcome("proved", n_steps, stopped=stopped, rlimit_used=s.used)


def counterexample_from_model(ts: TransitionSystem, m: z3.ModelRef, hit: int) -> Counterexample:
    s0 = {n: model_fraction(m, symbol_at(n, 0)) for n in STATE}
    gap, v, a, vl = box_state_floats(ts.box, s0["gap"], s0["v"], s0["v_lead"], s0["a"])
    lb = ts.lead
    acts, leads = [], []
    for k in range(hit):
        acts.append(float_within(model_fraction(m, symbol_at("action", k)), Fraction(-1), Fraction(1)))
        leads.append(float_within(model_fraction(m, symbol_at("a_lead", k)), lb.a_min_mps2, lb.a_max_mps2))
    gaps = tuple(float(model_fraction(m, symbol_at("gap", k))) for k in range(hit + 1))
    return Counterexample(gap, v, vl, a, float(ts.friction), tuple(acts), tuple(leads), "z3",
                          float(ts.params.dt_s), gaps)
