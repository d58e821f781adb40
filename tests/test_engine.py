"""The prover engine on hand-built queries: vacuity is UNKNOWN (never PROVED), a
counterexample that does not replay is ERROR (never REFUTED), and a z3/cvc5
disagreement is ERROR. Also SMT-LIB output, reconciliation and exit codes."""

from __future__ import annotations

from collections.abc import Callable
from fractions import Fraction

import pytest
import z3

from cageverify.prover import ProofReport
from cageverify.prover.engine import (
    Counterexample,
    ObligationResult,
    ProofVerdict,
    Query,
    QueryBuilder,
    cross_check,
    decide,
    format_value,
    reconcile,
    to_smtlib,
)

F = Fraction


class Recorder:
    """A replay that records what it was given and answers a fixed sentence."""

    def __init__(self, answer: str | None) -> None:
        self.answer = answer
        self.calls: list[Counterexample] = []

    def __call__(self, cex: Counterexample) -> str | None:
        self.calls.append(dict(cex))
        return self.answer


def query(premises: list[z3.BoolRef], conclusion: z3.BoolRef, qb: QueryBuilder,
          replay: Recorder, witnesses: dict[str, z3.ExprRef] | None = None,
          infinite_flags: dict[str, str] | None = None, oid: str = "test.q") -> Query:
    return Query(oid, "a hand-built query", qb, premises, conclusion,
                 witnesses if witnesses is not None else dict(qb.decls), replay,
                 infinite_flags or {})


# ---------------------------------------------------------------- decide


def test_proved() -> None:
    """x >= 0 implies x + 1 > 0: PROVED, and replay is never asked."""
    qb = QueryBuilder()
    x = qb.real("x")
    rec = Recorder("should not be called")
    r = decide(query([x >= 0], x + 1 > 0, qb, rec))
    assert r.verdict is ProofVerdict.PROVED
    assert r.counterexample is None and r.reason is None and rec.calls == []
    assert r.seconds >= 0


def test_vacuous_premises_are_unknown_not_proved() -> None:
    """x > 1 and x < 0 can never hold: anything would follow, so the verdict is
    UNKNOWN with a reason starting "vacuous", even for a false conclusion."""
    for conclusion_of in (lambda x: x > 5, lambda x: z3.BoolVal(False), lambda x: x == x):
        qb = QueryBuilder()
        x = qb.real("x")
        rec = Recorder(None)
        r = decide(query([x > 1, x < 0], conclusion_of(x), qb, rec))
        assert r.verdict is ProofVerdict.UNKNOWN
        assert r.verdict is not ProofVerdict.PROVED
        assert r.reason is not None and r.reason.startswith("vacuous")
        assert rec.calls == []


def test_single_false_premise_is_vacuous() -> None:
    """A single false premise is vacuous too."""
    qb = QueryBuilder()
    qb.real("x")
    r = decide(query([z3.BoolVal(False)], z3.BoolVal(True), qb, Recorder(None)))
    assert r.verdict is ProofVerdict.UNKNOWN and r.reason is not None and r.reason.startswith("vacuous")


def test_replayed_counterexample_is_refuted() -> None:
    """x >= 0 does not imply x > 1: REFUTED with an exact counterexample that the
    replay received and that really violates the conclusion."""
    qb = QueryBuilder()
    x = qb.real("x")
    rec = Recorder(None)
    r = decide(query([x >= 0], x > 1, qb, rec))
    assert r.verdict is ProofVerdict.REFUTED
    assert r.counterexample is not None
    v = r.counterexample["x"]
    assert isinstance(v, Fraction) and 0 <= v <= 1
    assert rec.calls == [{"x": v}]


def test_counterexample_that_does_not_replay_is_error() -> None:
    """If the replay (the runtime) does not confirm z3's counterexample, the
    verdict is ERROR (a bug in cageverify), never REFUTED."""
    qb = QueryBuilder()
    x = qb.real("x")
    rec = Recorder("the runtime says the property holds here")
    r = decide(query([x >= 0], x > 1, qb, rec))
    assert r.verdict is ProofVerdict.ERROR
    assert r.verdict is not ProofVerdict.REFUTED
    assert r.reason is not None and "does not replay" in r.reason
    assert "the runtime says the property holds here" in r.reason
    assert r.counterexample is not None and len(rec.calls) == 1


def test_irrational_counterexample_that_does_not_replay_is_unknown() -> None:
    """x * x = 2 forces x = sqrt(2): its rational approximation cannot replay, which
    is UNKNOWN (z3 was right, we cannot show it), not ERROR."""
    qb = QueryBuilder()
    x = qb.real("x")
    r = decide(query([x * x == 2, x > 0], x < 0, qb, Recorder("approximation misses")))
    assert r.verdict is ProofVerdict.UNKNOWN
    assert r.reason is not None and "irrational" in r.reason
    approx = r.counterexample["x"] if r.counterexample else None
    assert isinstance(approx, Fraction) and abs(approx * approx - 2) < F(1, 10**20)


def test_infinite_flags_become_none() -> None:
    """A witness paired with a true infinity flag is reported as None (+inf) and
    the flag itself is dropped from the counterexample."""
    qb = QueryBuilder()
    m, inf = qb.real("m"), qb.bool("m.inf")
    rec = Recorder(None)
    q = query([inf, m == 0], z3.Not(inf), qb, rec, witnesses={"m": m, "m.inf": inf},
              infinite_flags={"m": "m.inf"})
    r = decide(q)
    assert r.verdict is ProofVerdict.REFUTED
    assert r.counterexample == {"m": None}
    assert rec.calls == [{"m": None}]


def test_boolean_witnesses() -> None:
    """Boolean witnesses come back as Python booleans."""
    qb = QueryBuilder()
    b = qb.bool("fault")
    r = decide(query([b], z3.Not(b), qb, Recorder(None)))
    assert r.verdict is ProofVerdict.REFUTED and r.counterexample == {"fault": True}


def test_builder_refuses_duplicate_names() -> None:
    """A variable name is declared once per query."""
    qb = QueryBuilder()
    qb.real("x")
    with pytest.raises(ValueError, match="twice"):
        qb.real("x")
    with pytest.raises(ValueError, match="twice"):
        qb.bool("x")


# ---------------------------------------------------------------- SMT-LIB and cvc5


XQuery = Callable[[z3.ArithRef], tuple[list[z3.BoolRef], z3.BoolRef]]


def _x_query(make: XQuery) -> tuple[Query, ObligationResult]:
    """A one-variable query from ``make(x) -> (premises, conclusion)``, decided."""
    qb = QueryBuilder()
    premises, conclusion = make(qb.real("x"))
    q = query(premises, conclusion, qb, Recorder(None))
    return q, decide(q)


def test_smtlib_has_two_check_sats_and_the_declarations() -> None:
    """The SMT-LIB text declares every variable and checks twice."""
    qb = QueryBuilder()
    x, b = qb.real("x"), qb.bool("b")
    q = query([x >= 0, b], x > -1, qb, Recorder(None))
    text = to_smtlib(q, {"spec": "unit", "spec sha256": "00"})
    assert text.count("(check-sat)") == 2
    assert "(declare-fun x () Real)" in text and "(declare-fun b () Bool)" in text
    assert "; spec: unit" in text and "; obligation: test.q" in text
    assert text.index("(check-sat)") < text.index("(assert (not")


@pytest.mark.parametrize(("make", "answers", "verdict"), [
    (lambda x: ([x >= 0], x + 1 > 0), ("sat", "unsat"), ProofVerdict.PROVED),
    (lambda x: ([x >= 0], x > 1), ("sat", "sat"), ProofVerdict.REFUTED),
    (lambda x: ([x > 1, x < 0], x > 5), ("unsat", "unsat"), ProofVerdict.UNKNOWN),
], ids=["proved", "refuted", "vacuous"])
def test_cvc5_re_decides_the_smtlib_text(make: XQuery, answers: tuple[str, str],
                                         verdict: ProofVerdict) -> None:
    """cvc5 on the written SMT-LIB gives the answers z3's verdict implies, and
    reconcile says they agree."""
    q, r = _x_query(make)
    assert r.verdict is verdict
    got = cross_check(to_smtlib(q, {}), q.id)
    assert got == answers
    rec = reconcile(r, got)
    assert rec.verdict is verdict
    assert rec.cross_check is not None and "agrees" in rec.cross_check


def test_cross_check_rejects_broken_smtlib() -> None:
    """Text cvc5 cannot parse is a RuntimeError, not an answer."""
    with pytest.raises(RuntimeError):
        cross_check("(set-logic ALL)\n(declare-fun x () Real)\n(assert (> x))\n(check-sat)\n", "bad")


def _result(verdict: ProofVerdict, cex: Counterexample | None = None, reason: str | None = None) -> ObligationResult:
    return ObligationResult("test.q", "a hand-built query", verdict, cex, reason, 0.25)


@pytest.mark.parametrize(("result", "cvc5"), [
    (_result(ProofVerdict.PROVED), ("sat", "sat")),
    (_result(ProofVerdict.PROVED), ("unsat", "unsat")),
    (_result(ProofVerdict.REFUTED, {"x": F(0)}), ("sat", "unsat")),
    (_result(ProofVerdict.UNKNOWN, reason="vacuous: the premises are unsatisfiable"), ("sat", "unsat")),
])
def test_disagreement_is_error(result: ObligationResult, cvc5: tuple[str, str]) -> None:
    """z3 and cvc5 disagreeing is an ERROR whatever z3 said, loudly marked."""
    r = reconcile(result, cvc5)
    assert r.verdict is ProofVerdict.ERROR
    assert r.reason is not None and "disagree" in r.reason
    assert r.cross_check is not None and "DISAGREES" in r.cross_check
    assert (r.id, r.seconds) == (result.id, result.seconds)


@pytest.mark.parametrize(("result", "cvc5"), [
    (_result(ProofVerdict.PROVED), ("sat", "unsat")),
    (_result(ProofVerdict.REFUTED, {"x": F(0)}), ("sat", "sat")),
    (_result(ProofVerdict.UNKNOWN, reason="vacuous: the premises are unsatisfiable"), ("unsat", "unsat")),
])
def test_agreement_keeps_the_verdict(result: ObligationResult, cvc5: tuple[str, str]) -> None:
    """Agreement keeps verdict, counterexample and reason, and says so."""
    r = reconcile(result, cvc5)
    assert (r.verdict, r.counterexample, r.reason) == (result.verdict, result.counterexample,
                                                       result.reason)
    assert r.cross_check == f"cvc5: {cvc5[0]}, {cvc5[1]} (agrees)"


def test_unknown_or_failed_cvc5_is_not_compared() -> None:
    """cvc5 answering unknown, or failing to run, leaves the verdict alone."""
    r = reconcile(_result(ProofVerdict.PROVED), ("sat", "unknown"))
    assert r.verdict is ProofVerdict.PROVED and r.cross_check is not None and "not compared" in r.cross_check
    r = reconcile(_result(ProofVerdict.PROVED), "parse error")
    assert r.verdict is ProofVerdict.PROVED and r.cross_check == "cvc5 failed: parse error"


# ---------------------------------------------------------------- values and reports


@pytest.mark.parametrize(("value", "text"), [
    (F(8, 5), "8/5"), (F(-1), "-1"), (F(0), "0"), (None, "inf"), (True, "true"), (False, "false"),
])
def test_format_value(value: Fraction | bool | None, text: str) -> None:
    """Counterexample values print exactly."""
    assert format_value(value) == text


def test_result_to_json() -> None:
    """The JSON form of a result: exact strings, the work budget and what it used,
    whether it is reproducible; seconds optional."""
    r = ObligationResult("TH.continuity", "d", ProofVerdict.REFUTED, {"TH.metric": F(8, 5), "left": F(1, 5)}, None,
               0.123456, "cvc5: sat, sat (agrees)", rlimit=1000, rlimit_count=656)
    j = r.to_json()
    assert j == {"id": "TH.continuity", "description": "d", "verdict": "refuted",
                 "counterexample": {"TH.metric": "8/5", "left": "1/5"}, "reason": None,
                 "budget": {"rlimit": 1000}, "rlimit_count": 656, "reproducible": True,
                 "seconds": 0.1235, "cross_check": "cvc5: sat, sat (agrees)"}
    assert "seconds" not in r.to_json(with_seconds=False)


@pytest.mark.parametrize(("verdicts", "code"), [
    ([ProofVerdict.PROVED, ProofVerdict.PROVED], 0),
    ([ProofVerdict.PROVED, ProofVerdict.REFUTED], 1),
    ([ProofVerdict.PROVED, ProofVerdict.UNKNOWN], 3),
    ([ProofVerdict.PROVED, ProofVerdict.ERROR], 3),
    ([ProofVerdict.REFUTED, ProofVerdict.UNKNOWN], 1),
    ([ProofVerdict.REFUTED, ProofVerdict.ERROR], 3),
])
def test_report_exit_codes(verdicts: list[ProofVerdict], code: int) -> None:
    """0 all proved, 1 a refutation, 3 inconclusive; an internal error always wins."""
    results = tuple(ObligationResult(f"q{i}", "", v, None, None, 0.0) for i, v in enumerate(verdicts))
    report = ProofReport("s", "0" * 64, "s.toml", results)
    assert report.exit_code == code
    assert sum(report.counts().values()) == len(verdicts)
    doc = report.to_json()
    assert doc["summary"]["total"] == len(verdicts)
    with pytest.raises(KeyError):
        report.result("nope")
