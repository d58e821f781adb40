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
"""

from __future__ import annotations

import enum
import logging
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


class Verdict(enum.Enum):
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
class Result:
    id: str
    description: str
    verdict: Verdict
    counterexample: Counterexample | None
    reason: str | None
    seconds: float
    cross_check: str | None = None

    def to_json(self, *, with_seconds: bool = True) -> dict[str, Any]:
        out: dict[str, Any] = {
            "id": self.id,
            "description": self.description,
            "verdict": self.verdict.value,
            "counterexample": None if self.counterexample is None
            else {k: format_value(v) for k, v in self.counterexample.items()},
            "reason": self.reason,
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


def _solver(timeout_s: float) -> z3.Solver:
    s = z3.Solver()
    s.set("timeout", max(1, int(timeout_s * 1000)))
    return s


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


def decide(query: Query, *, timeout_s: float = 30.0) -> Result:
    """Decide one query: vacuity check, refutation, replay."""
    start = time.perf_counter()

    def done(verdict: Verdict, cex: Counterexample | None = None, reason: str | None = None) -> Result:
        return Result(query.id, query.description, verdict, cex, reason, time.perf_counter() - start)

    s = _solver(timeout_s)
    s.add(*query.premises)
    pre = s.check()
    if pre == z3.unsat:
        return done(Verdict.UNKNOWN, reason="vacuous: the premises are unsatisfiable")
    if pre == z3.unknown:
        return done(Verdict.UNKNOWN, reason=f"premises: z3 says unknown ({s.reason_unknown()})")

    s.push()
    s.add(z3.Not(query.conclusion))
    res = s.check()
    if res == z3.unsat:
        return done(Verdict.PROVED)
    if res == z3.unknown:
        return done(Verdict.UNKNOWN, reason=f"z3 says unknown ({s.reason_unknown()})")

    model = s.model()
    cex: Counterexample = {}
    exact = True
    for name, term in query.witnesses.items():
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
        return done(Verdict.REFUTED, cex)
    if not exact:
        return done(Verdict.UNKNOWN, cex,
                    reason=f"z3's counterexample is irrational and its rational approximation "
                           f"does not replay ({problem})")
    log.error("counterexample of %s does not replay: %s", query.id, problem)
    return done(Verdict.ERROR, cex,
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


def cross_check(smtlib: str, name: str, timeout_s: float = 30.0) -> tuple[str, str]:
    """Re-decide an SMT-LIB2 script with cvc5: its (premises, refutation) answers."""
    import cvc5

    tm = cvc5.TermManager()
    solver = cvc5.Solver(tm)
    solver.setOption("tlimit-per", str(max(1, int(timeout_s * 1000))))
    sm = cvc5.SymbolManager(tm)
    parser = cvc5.InputParser(solver, sm)
    parser.setStringInput(cvc5.InputLanguage.SMT_LIB_2_6, smtlib, name)
    answers: list[str] = []
    while True:
        cmd = parser.nextCommand()
        if cmd.isNull():
            break
        out = cmd.invoke(solver, sm).strip()
        if out in {"sat", "unsat", "unknown"}:
            answers.append(out)
        elif out.startswith("(error"):
            raise RuntimeError(f"cvc5 rejected {name}: {out}")
    if len(answers) != 2:
        raise RuntimeError(f"cvc5 gave {len(answers)} answers for {name}, expected 2")
    return answers[0], answers[1]


def z3_answers(result: Result) -> tuple[str, str] | None:
    """What z3 answered to the two check-sats of a decided query, when known."""
    if result.verdict is Verdict.PROVED:
        return "sat", "unsat"
    if result.verdict in (Verdict.REFUTED, Verdict.ERROR) and result.counterexample is not None:
        return "sat", "sat"
    if result.reason and result.reason.startswith("vacuous"):
        return "unsat", "unsat"
    return None


def reconcile(result: Result, cvc5_answers: tuple[str, str] | str) -> Result:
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
    return Result(result.id, result.description, Verdict.ERROR, result.counterexample,
                  f"internal error: solvers disagree (z3: {mine[0]}, {mine[1]}; "
                  f"cvc5: {cvc5_answers[0]}, {cvc5_answers[1]})",
                  result.seconds, note + " (DISAGREES)")
