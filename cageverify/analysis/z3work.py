"""A z3 solver whose answer is a function of its input: own context, fixed seed, work budget.

Why each part:

* **own context**: z3's state (term ids, caches, the resource counter) is per
  :class:`z3.Context`; a solver in the shared global context can answer
  differently after other queries ran in the process. Formulas built in any
  context are translated in.
* **fixed seed**: ``random_seed`` 0, whatever the global parameters say.
* **work budget**: z3's ``rlimit`` (resource units) counts work, not seconds. A
  solver's ``rlimit`` applies to each ``check()`` afresh (measured with z3 5.5),
  while the context's ``rlimit count`` is cumulative; :class:`BudgetedSolver`
  charges every check to one budget by giving each the units that are left.
  z3 may overshoot a limit a little before it stops, deterministically.
  Parameters are set only outside a push: setting one inside a push made z3 5.5
  re-solve from scratch (a 12-step BMC query went from 9 s to over 60 s).
* **wall-clock guard** (optional, outer): a verdict it cuts short is ``unknown``
  with the reason "wall-clock guard" and :attr:`BudgetedSolver.guard_hit` set, so
  callers flag it as not reproducible. An ``unknown`` is classified by the
  prover's :func:`~cageverify.prover.engine.classify_unknown`, so every z3 user
  says the same thing for the same cause. (The prover's ``Budgeted`` arms one
  obligation's solver the same way; this class adds the own context, the
  translation and the push-aware arming the BMC unrolling needs.)

Two helpers every z3 user of the analysis shares: :func:`z3_rational` (a rational as
an exact z3 real) and :func:`model_fraction` (a model's value as a rational).
"""

from __future__ import annotations

import time
from fractions import Fraction
from typing import Any

import z3

from cageverify.errors import InternalError
from cageverify.prover.engine import WALL_CLOCK_GUARD, budget_reason, classify_unknown

GUARD_REASON = WALL_CLOCK_GUARD


class BudgetedSolver:
    """A solver in a fresh context with ``rlimit`` units for all its checks together."""

    def __init__(self, rlimit: int, *, guard_deadline: float | None = None, logic: str | None = "QF_LRA",
                 tactic: Any = None) -> None:
        if isinstance(rlimit, bool) or not isinstance(rlimit, int) or rlimit < 1:
            raise ValueError(f"rlimit must be a positive integer, got {rlimit!r}")
        self.ctx = z3.Context()
        if tactic is not None:
            self.solver = tactic(self.ctx).solver()
        elif logic is not None:
            self.solver = z3.SolverFor(logic, ctx=self.ctx)
        else:
            self.solver = z3.Solver(ctx=self.ctx)
        if tactic is None:  # a tactic's solver takes its seeds from the tactic's parameters
            self.solver.set("random_seed", 0)
        self.rlimit = rlimit
        self.guard_deadline = guard_deadline
        self.guard_hit = False
        self.reason: str | None = None
        self._depth = 0
        self._armed = False
        self._arm_reason: str | None = None
        self._pending: list[Any] = []
        self._start = self._count()

    def _count(self) -> int:
        st = self.solver.statistics()
        keys = st.keys()  # a z3 Statistics object has no __contains__
        return int(st.get_key_value("rlimit count")) if "rlimit count" in keys else 0

    @property
    def used(self) -> int:
        """Resource units spent by this solver's checks so far."""
        return self._count() - self._start

    def tr(self, f: Any) -> Any:
        """``f`` (built in any context) in this solver's context."""
        return f if f.ctx == self.ctx else f.translate(self.ctx)

    def add(self, *fs: Any) -> None:
        """Assert ``fs``; they reach z3 in one batch at the next push or check (z3 5.5
        spent 2-4x the work on a BMC unrolling asserted step by step)."""
        self._pending.extend(fs)

    def _flush(self) -> None:
        if self._pending:
            self.solver.add(*[self.tr(f) for f in self._pending])
            self._pending.clear()

    def _arm(self) -> bool:
        """Give the next check what is left of the budget (and the guard's time); False
        (with :attr:`reason`) when nothing is left."""
        self.reason = None
        left = self.rlimit - self.used
        if left <= 0:
            self.reason = budget_reason(self.rlimit)
            return False
        if self.guard_deadline is not None:
            t = self.guard_deadline - time.perf_counter()
            if t <= 0:
                self.guard_hit, self.reason = True, GUARD_REASON
                return False
            self.solver.set("timeout", max(1, int(t * 1000)))
        self.solver.set("rlimit", left)
        return True

    def push(self) -> None:
        """Arm the budget, then push (the next check inside is charged to what is left)."""
        self._flush()
        if self._depth == 0:
            self._armed = self._arm()
            self._arm_reason = self.reason
        self._depth += 1
        self.solver.push()

    def pop(self) -> None:
        self._pending.clear()  # asserted inside the scope being left: never flushed, so gone
        self._depth -= 1
        self.solver.pop()

    def model(self) -> z3.ModelRef:
        return self.solver.model()

    def check(self) -> z3.CheckSatResult:
        """sat, unsat, or unknown with :attr:`reason` set (budget, guard or z3's own)."""
        self._flush()
        if self._depth == 0:
            armed = self._arm()
        else:
            armed, self.reason = self._armed, self._arm_reason
        if not armed:
            return z3.unknown
        self.reason = None
        r = self.solver.check()
        if r == z3.unknown:  # one classification for every z3 user (prover.engine)
            past = self.guard_deadline is not None and time.perf_counter() >= self.guard_deadline
            self.reason, reproducible = classify_unknown(self.solver.reason_unknown(), self.used, self.rlimit, past)
            self.guard_hit = not reproducible
        return r


def z3_rational(x: Fraction) -> z3.ArithRef:
    """The exact z3 real of a rational."""
    return z3.RealVal(f"{x.numerator}/{x.denominator}")


def model_fraction(m: z3.ModelRef, t: z3.ExprRef) -> Fraction:
    """The value of ``t`` in the model ``m`` as an exact rational (an algebraic one within
    10^-30), ``t`` translated into the model's context first."""
    if t.ctx != m.ctx:  # the model comes from a solver in its own context (BudgetedSolver)
        t = t.translate(m.ctx)
    val = m.eval(t, model_completion=True)
    if z3.is_rational_value(val):
        return Fraction(val.numerator_as_long(), val.denominator_as_long())
    if z3.is_algebraic_value(val):
        ap = val.approx(30)
        return Fraction(ap.numerator_as_long(), ap.denominator_as_long())
    raise InternalError(f"unexpected model value {val} for {t}")


__all__ = ["GUARD_REASON", "BudgetedSolver", "model_fraction", "z3_rational"]
