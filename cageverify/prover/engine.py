"""Deciding proof obligations with z3: encode, then decide, then replay.

An obligation is a :class:`Query`: premises (the domain and definitions) and a
conclusion. It is decided in two steps, following z3's own examples (refute the
negation) and pysmt's separation of encoding from deciding:

1. *vacuity*: the premises alone must be satisfiable, otherwise the
   obligation would be "proved" of nothing; an unsatisfiable premise set is
   reported as UNKNOWN, never PROVED;
2. *refutation*: premises and the negated conclusion. ``unsat`` is PROVED;
   ``sat`` gives a model, which is turned into an exact counterexample and
   **replayed** (exact rationals and the runtime's numpy evaluator). A
   counterexample that does not replay is an ERROR (a bug in cageverify),
   never a refutation. ``unknown`` is UNKNOWN with z3's reason.

Every query can be written as an SMT-LIB2 file (two ``check-sat``: premises,
then premises with the negated conclusion) and re-decided by cvc5 from that
very text (:func:`cross_check`).

Verdicts are a function of the query and the budget, nothing else:

* each obligation is decided in its own fresh ``z3.Context`` (its terms are
  translated there), so no verdict and no work count depends on what z3 did
  before in the process (z3's resource counter is per context and cumulative,
  z3 issue #6022; a solver's learnt state is per context too);
* solver seeds are fixed (``random_seed``, ``smt.random_seed``; the module-only
  ``sat.random_seed`` and ``nlsat.seed`` are pinned globally to their default 0);
* the budget that can turn an answer into ``unknown`` is *work*, z3's
  ``rlimit`` in resource units (:data:`DEFAULT_RLIMIT`), for both check-sats of
  an obligation together; the units each obligation used are in the result;
* a wall-clock limit remains only as an outer guard (:data:`DEFAULT_GUARD_S`):
  an answer it cuts short is ``unknown`` with the reason "wall-clock guard"
  and ``reproducible = False``, the only verdict that may differ on a slower
  machine.
"""

from __future__ import annotations

import enum
import logging
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from fractions import Fraction
from typing import Any

import z3

log = logging.getLogger(__name__)

#: a counterexample value: an exact rational, a boolean, or None for +inf
CexValue = Fraction | bool | None
Counterexample = dict[str, CexValue]


#: z3's work budget per obligation [resource units], both check-sats together.
#: Measured with z3 5.5 (``rlimit count`` of a fresh context, see
#: tests/test_determinism_prover.py): the bundled spec's obligations use at most
#: 821,908 units (semantics.risk_monotone; every other one under 14,000), the
#: repaired and broken specs of the tests at most 1,598,766 (risk_monotone of the
#: smoothed repair), random specs of property_tests well under that. 32e6 is 20x
#: the largest and 39x the bundled table's. How fast z3 counts depends on the
#: theory: ~1-2e6 units/s on these queries and on linear case splits, so a hard
#: linear query stops after tens of seconds; nonlinear (nlsat) search counts far
#: slower, and that is what the wall-clock guard is for.
DEFAULT_RLIMIT = 32_000_000
#: the outer wall-clock guard per obligation [s]: generous, so that it never
#: decides a verdict that the work budget would not (module docstring)
DEFAULT_GUARD_S = 600.0
#: cvc5's work budget per obligation [cvc5's resource units] (cross-check and
#: check-ledger only): the bundled obligations use at most 32,819, the tests'
#: specs at most 46,174 (where cvc5 decides them at all); 1e6 is over 20x that
DEFAULT_CVC5_RLIMIT = 1_000_000
#: the reason of an answer the wall-clock guard cut short (never reproducible)
WALL_CLOCK_GUARD = "wall-clock guard"  # as cageverify.analysis.z3work.GUARD_REASON


class ProofVerdict(enum.Enum):
    PROVED = "proved"
    REFUTED = "refuted"
    UNKNOWN = "unknown"
    ERROR = "error"  # cageverify contradicted itself: a bug, never a verdict on the spec


class QueryBuilder:
    """Creates the variables of one query and remembers them for SMT-LIB output."""

    def __init__(self) -> None:
        self.decls: dict[str, z3.ExprRef] = {}

    def real(self, name: str) -> z3.ArithRef:
        if name in self.decls:
            raise ValueError(f"variable {name} declared twice")
        v = z3.Real(name)
        self.decls[name] = v
        return v

    def bool(self, name: str) -> z3.BoolRef:
        if name in self.decls:
            raise ValueError(f"variable {name} declared twice")
        v = z3.Bool(name)
        self.decls[name] = v
        return v


#: replay(counterexample) -> None if the counterexample confirms the violation,
#: else a sentence saying why not
Replay = Callable[[Counterexample], str | None]


@dataclass
class Query:
    id: str
    description: str
    builder: QueryBuilder
    premises: list[z3.BoolRef]
    conclusion: z3.BoolRef
    #: named terms whose model values make up the counterexample, in order
    witnesses: dict[str, z3.ExprRef]
    replay: Replay
    #: witnesses that are +inf when the paired boolean witness is true
    infinite_flags: Mapping[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class ObligationResult:
    id: str
    description: str
    verdict: ProofVerdict
    counterexample: Counterexample | None
    reason: str | None
    seconds: float
    cross_check: str | None = None
    #: z3's work budget (resource units) the verdict was reached under
    rlimit: int = DEFAULT_RLIMIT
    #: the resource units z3 used on this obligation (both check-sats; None if z3 never ran)
    rlimit_count: int | None = None
    #: False only when the wall-clock guard cut the answer short: another run may differ
    reproducible: bool = True

    def to_json(self, *, with_seconds: bool = True) -> dict[str, Any]:
        out: dict[str, Any] = {
            "id": self.id,
            "description": self.description,
            "verdict": self.verdict.value,
            "counterexample": None if self.counterexample is None
            else {k: format_value(v) for k, v in self.counterexample.items()},
            "reason": self.reason,
            "budget": {"rlimit": self.rlimit},
            "rlimit_count": self.rlimit_count,
            "reproducible": self.reproducible,
        }
        if with_seconds:
            out["seconds"] = round(self.seconds, 4)
        if self.cross_check is not None:
            out["cross_check"] = self.cross_check
        return out


def format_value(v: CexValue) -> str:
    """Exact text of a counterexample value: ``8/5``, ``-1``, ``inf``, ``true``."""
    if v is None:
        return "inf"
    if isinstance(v, bool):
        return "true" if v else "false"
    return str(v.numerator) if v.denominator == 1 else f"{v.numerator}/{v.denominator}"


# ----------------------------------------------------------------- deciding


# z3's rlimit, measured (z3 4.12-5.5, tests/test_determinism_prover.py pins it):
# ``s.set("rlimit", N)`` bounds *each* ``check()`` to N units beyond the
# context's counter at the start of that check, while the statistic
# ``rlimit count`` is the context's counter, cumulative over every check of
# every solver of that context (z3 issue #6022). With one solver on one
# context, several checks with rlimit N may together use far more than N, and
# a second check's count includes the first's. So each obligation gets a fresh
# context and one solver, the second check is given only what the first left
# over (one budget per obligation), and the final counter is exactly the
# obligation's work. An exhausted rlimit says "canceled", like a timeout: the
# counter, not the reason string, tells them apart. rlimit 0 means no limit to
# z3, so a budget is always >= 1.

_GLOBAL_SEEDS = ("sat.random_seed", "nlsat.seed")  # module parameters no Solver.set accepts


def _pin_global_seeds() -> None:
    """Pin z3's module-only seeds to their default 0 (a no-op unless someone changed them)."""
    for key in _GLOBAL_SEEDS:
        if z3.get_param(key) != "0":
            z3.set_param(key, 0)


def fresh_solver(ctx: z3.Context) -> z3.Solver:
    """A solver with fixed seeds on ``ctx`` (budgets are set per check: :class:`Budgeted`)."""
    _pin_global_seeds()
    s = z3.Solver(ctx=ctx)
    s.set("random_seed", 0)
    s.set("smt.random_seed", 0)
    return s


def rlimit_count(s: z3.Solver) -> int:
    """The context's resource counter as a solver's statistics report it."""
    st = s.statistics()
    keys = st.keys()  # a z3 Statistics object is indexed by position, not by key
    return int(st.get_key_value("rlimit count")) if "rlimit count" in keys else 0


class Budgeted:
    """One obligation's checks on one solver of a fresh context: a shared work
    budget, and the wall-clock guard outside it.

    :meth:`arm` gives the next ``check()`` what is left of the budget (call it
    outside any push: z3 5.5 may re-solve from scratch after a parameter change
    inside one); after an ``unknown``, :attr:`why` says whether the budget ran
    out (reproducible), the guard cut it short (not reproducible) or z3 gave up
    on its own (reproducible: the reason is z3's)."""

    def __init__(self, s: z3.Solver, rlimit: int, guard_s: float) -> None:
        if isinstance(rlimit, bool) or not isinstance(rlimit, int) or rlimit < 1:
            raise ValueError(f"rlimit must be a positive integer, got {rlimit!r}")
        if not (isinstance(guard_s, int | float) and guard_s >= 0 and not math.isnan(guard_s)):
            raise ValueError(f"the wall-clock guard must be >= 0 seconds, got {guard_s!r}")
        self.s, self.rlimit, self.guard_s = s, rlimit, float(guard_s)
        self.deadline = time.monotonic() + self.guard_s
        self.base = rlimit_count(s)  # 0 on a fresh context; kept so a reused one still counts right
        self.why: str | None = None
        self.reproducible = True
        self._armed = False

    @property
    def used(self) -> int:
        """Resource units this obligation's checks have used so far."""
        return rlimit_count(self.s) - self.base

    def arm(self) -> bool:
        """Set the next check's rlimit (what is left) and timeout (the guard's time
        left); False, with :attr:`why`, when either is gone."""
        left_s = self.deadline - time.monotonic()
        left = self.rlimit - self.used
        self._armed = False
        if left_s <= 0:  # checked before solving: a zero guard never races the solver
            self.why, self.reproducible = WALL_CLOCK_GUARD, False
        elif left < 1:  # rlimit 0 would mean "no limit" to z3
            self.why = budget_reason(self.rlimit)
        else:
            self.s.set("rlimit", left)
            self.s.set("timeout", max(1, math.ceil(left_s * 1000)))
            self._armed = True
        return self._armed

    def check(self) -> z3.CheckSatResult:
        """sat, unsat, or unknown with :attr:`why` (arms first unless :meth:`arm` just did)."""
        if not (self._armed or self.arm()):
            return z3.unknown
        self._armed = False
        res = self.s.check()
        if res == z3.unknown:
            self.why, self.reproducible = classify_unknown(
                self.s.reason_unknown(), self.used, self.rlimit, time.monotonic() >= self.deadline)
        return res


def budget_reason(rlimit: int) -> str:
    return f"z3 work budget exhausted (rlimit {rlimit} resource units)"


def classify_unknown(z3_reason: str, used: int, rlimit: int, past_deadline: bool) -> tuple[str, bool]:
    """(reason, reproducible) of a z3 ``unknown``.

    The work counter decides first: a spent rlimit stops z3 at the same point on
    any machine (z3 reports it as "canceled", like a timeout). Otherwise a
    "canceled"/"timeout" can only be the guard's timer (or an interrupt), and
    so is anything past the deadline: not reproducible. Anything else is z3's
    own, deterministic give-up (e.g. an incomplete theory)."""
    if used >= rlimit:
        return budget_reason(rlimit), True
    if past_deadline or z3_reason in ("canceled", "timeout", "interrupted from keyboard"):
        return WALL_CLOCK_GUARD, False
    return f"z3 says unknown ({z3_reason})", True


def _model_value(model: z3.ModelRef, term: z3.ExprRef) -> tuple[CexValue, bool]:
    """(exact value, whether it is exact). Irrational algebraic values come back
    as a close rational and ``False``."""
    val = model.eval(term, model_completion=True)
    if z3.is_true(val):
        return True, True
    if z3.is_false(val):
        return False, True
    if z3.is_rational_value(val):
        return Fraction(val.numerator_as_long(), val.denominator_as_long()), True
    if z3.is_algebraic_value(val):
        approx = val.approx(30)
        return Fraction(approx.numerator_as_long(), approx.denominator_as_long()), False
    raise TypeError(f"unexpected model value {val} for {term}")


def _translated(query: Query, ctx: z3.Context) -> tuple[list[z3.BoolRef], z3.BoolRef, dict[str, z3.ExprRef]]:
    """The query's premises, conclusion and witnesses, copied into ``ctx``."""
    premises = [p.translate(ctx) for p in query.premises]
    return premises, query.conclusion.translate(ctx), {k: t.translate(ctx) for k, t in query.witnesses.items()}


def decide(query: Query, *, rlimit: int = DEFAULT_RLIMIT, guard_s: float = DEFAULT_GUARD_S) -> ObligationResult:
    """Decide one query: vacuity check, refutation, replay, in a fresh z3 context
    under a work budget of ``rlimit`` units (module docstring)."""
    start = time.perf_counter()
    ctx = z3.Context()
    s = fresh_solver(ctx)
    run = Budgeted(s, rlimit, guard_s)

    def done(verdict: ProofVerdict, cex: Counterexample | None = None, reason: str | None = None) -> ObligationResult:
        return ObligationResult(query.id, query.description, verdict, cex, reason, time.perf_counter() - start,
                      rlimit=rlimit, rlimit_count=run.used, reproducible=run.reproducible)

    premises, conclusion, witnesses = _translated(query, ctx)
    s.add(*premises)
    pre = run.check()
    if pre == z3.unsat:
        return done(ProofVerdict.UNKNOWN, reason="vacuous: the premises are unsatisfiable")
    if pre == z3.unknown:
        return done(ProofVerdict.UNKNOWN, reason=run.why if not run.reproducible else f"premises: {run.why}")

    run.arm()  # outside the push (Budgeted)
    s.push()
    s.add(z3.Not(conclusion))
    res = run.check()
    if res == z3.unsat:
        return done(ProofVerdict.PROVED)
    if res == z3.unknown:
        return done(ProofVerdict.UNKNOWN, reason=run.why)

    model = s.model()
    cex: Counterexample = {}
    exact = True
    for name, term in witnesses.items():
        value, is_exact = _model_value(model, term)
        exact = exact and is_exact
        cex[name] = value
    for name, flag in query.infinite_flags.items():
        if cex.get(flag) is True:
            cex[name] = None
    for flag in set(query.infinite_flags.values()):
        cex.pop(flag, None)
    problem = query.replay(cex)
    if problem is None:
        return done(ProofVerdict.REFUTED, cex)
    if not exact:
        return done(ProofVerdict.UNKNOWN, cex,
                    reason=f"z3's counterexample is irrational and its rational approximation "
                           f"does not replay ({problem})")
    log.error("counterexample of %s does not replay: %s", query.id, problem)
    return done(ProofVerdict.ERROR, cex,
                reason=f"internal error: z3's counterexample does not replay ({problem})")


# ----------------------------------------------------------------- SMT-LIB


def to_smtlib(query: Query, header: Mapping[str, str]) -> str:
    """The query as an SMT-LIB2 script any solver can re-check.

    First ``check-sat``: the premises (expected ``sat``: not vacuous).
    Second: premises and the negated conclusion (``unsat`` means PROVED).
    """
    lines = [f"; {k}: {v}" for k, v in header.items()]
    lines += [
        f"; obligation: {query.id}",
        f"; {query.description}",
        "; check-sat #1: premises alone, expected sat (the obligation is not vacuous)",
        "; check-sat #2: premises and the negated conclusion: unsat = proved, sat = refuted",
        "(set-logic ALL)",
        "(set-option :produce-models true)",
    ]
    for var in query.builder.decls.values():
        lines.append(f"(declare-fun {var.sexpr()} () {var.sort().sexpr()})")  # sexpr quotes |odd names|
    lines += [f"(assert {p.sexpr()})" for p in query.premises]
    lines.append("(check-sat)")
    lines.append(f"(assert {z3.Not(query.conclusion).sexpr()})")
    lines.append("(check-sat)")
    return "\n".join(lines) + "\n"


def cross_check(smtlib: str, name: str, rlimit: int = DEFAULT_CVC5_RLIMIT,
                guard_s: float = DEFAULT_GUARD_S, *, explain: list[str] | None = None) -> tuple[str, str]:
    """Re-decide an SMT-LIB2 script with cvc5: its (premises, refutation) answers.

    cvc5's budget is work too: ``rlimit`` is its cumulative resource limit over
    the whole script (a fresh solver per script, so per obligation, like z3's;
    cvc5's ``rlimit-per`` would be per check), with a fixed seed; ``tlimit-per``
    stays only as the outer wall-clock guard, per check. An ``unknown`` answer
    comes back as ``"unknown"``; cvc5's explanation (``RESOURCEOUT`` for the
    budget, ``TIMEOUT`` for the guard) is appended to ``explain``."""
    import cvc5

    if not (isinstance(rlimit, int) and rlimit >= 1):
        raise ValueError(f"rlimit must be a positive integer, got {rlimit!r}")
    tm = cvc5.TermManager()
    solver = cvc5.Solver(tm)
    solver.setOption("seed", "0")
    solver.setOption("rlimit", str(rlimit))
    solver.setOption("tlimit-per", str(max(1, math.ceil(guard_s * 1000))))
    sm = cvc5.SymbolManager(tm)
    parser = cvc5.InputParser(solver, sm)
    parser.setStringInput(cvc5.InputLanguage.SMT_LIB_2_6, smtlib, name)
    answers: list[str] = []
    while True:
        cmd = parser.nextCommand()
        if cmd.isNull():
            break
        out = cmd.invoke(solver, sm).strip()
        if out in {"sat", "unsat"}:
            answers.append(out)
        elif out == "unknown" or out.startswith("unknown "):  # cvc5 prints "unknown (RESOURCEOUT)"
            answers.append("unknown")
            if explain is not None:
                explain.append(f"check-sat #{len(answers)}: {out[len('unknown'):].strip(' ()') or 'no reason'}")
        elif out.startswith("(error"):
            raise RuntimeError(f"cvc5 rejected {name}: {out}")
    if len(answers) != 2:
        raise RuntimeError(f"cvc5 gave {len(answers)} answers for {name}, expected 2")
    return answers[0], answers[1]


def z3_answers(result: ObligationResult) -> tuple[str, str] | None:
    """What z3 answered to the two check-sats of a decided query, when known."""
    if result.verdict is ProofVerdict.PROVED:
        return "sat", "unsat"
    if result.verdict in (ProofVerdict.REFUTED, ProofVerdict.ERROR) and result.counterexample is not None:
        return "sat", "sat"
    if result.reason and result.reason.startswith("vacuous"):
        return "unsat", "unsat"
    return None


def reconcile(result: ObligationResult, cvc5_answers: tuple[str, str] | str) -> ObligationResult:
    """Fold cvc5's answers into a result; a disagreement is an ERROR, loudly."""
    if isinstance(cvc5_answers, str):  # cvc5 could not run on it
        return replace(result, cross_check=f"cvc5 failed: {cvc5_answers}")
    mine = z3_answers(result)
    note = f"cvc5: {cvc5_answers[0]}, {cvc5_answers[1]}"
    if mine is None or "unknown" in cvc5_answers:
        return replace(result, cross_check=note + " (not compared: an answer is unknown)")
    if tuple(mine) == tuple(cvc5_answers):
        return replace(result, cross_check=note + " (agrees)")
    log.error("solver disagreement on %s: z3 %s, cvc5 %s", result.id, mine, cvc5_answers)
    return replace(result, verdict=ProofVerdict.ERROR,
                   reason=f"internal error: solvers disagree (z3: {mine[0]}, {mine[1]}; "
                          f"cvc5: {cvc5_answers[0]}, {cvc5_answers[1]})",
                   cross_check=note + " (DISAGREES)")
