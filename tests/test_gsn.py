"""The GSN argument: reading, every well-formedness rule (one bad case file each), assessment."""

from __future__ import annotations

import copy
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from cageverify import evidence as ev
from cageverify.errors import InputError
from cageverify.report import gsn
from cageverify.report.gsn import CaseError, NodeState

REPO = Path(__file__).resolve().parent.parent
REAL_CASE = REPO / "reports" / "safety_case.toml"

Doc = dict[str, Any]


def base() -> Doc:
    """A small well-formed case: G0 -> S0 -> {G1 -> Sn1, G2 -> Sn2}."""
    return {
        "schema": 1,
        "title": "test case",
        "hazard": [{"id": "H1", "text": "collision"}],
        "requirement": [{"id": "SR1", "text": "brake at contact", "hazards": ["H1"], "claims": ["G1"]}],
        "evidence": [{"id": "EV-a", "kind": "prove", "text": "proofs"},
                     {"id": "EV-b", "kind": "audit", "text": "audits"}],
        "goal": [{"id": "G0", "text": "safe", "supported_by": ["S0"], "in_context_of": ["C1"]},
                 {"id": "G1", "text": "rules right", "supported_by": ["Sn1"]},
                 {"id": "G2", "text": "loop safe", "supported_by": ["Sn2"]}],
        "strategy": [{"id": "S0", "text": "over the parts", "supported_by": ["G1", "G2"],
                      "in_context_of": ["J1", "A1"]}],
        "solution": [{"id": "Sn1", "text": "proof", "evidence": ["EV-a#TH.range"]},
                     {"id": "Sn2", "text": "audit", "evidence": ["EV-b"]}],
        "context": [{"id": "C1", "text": "domain"}],
        "assumption": [{"id": "A1", "text": "simulator faithful"}],
        "justification": [{"id": "J1", "text": "the cage arbitrates"}],
    }


def _value(v: object) -> str:
    return json.dumps(v) if not isinstance(v, bool) else ("true" if v else "false")


def to_toml(doc: Doc) -> str:
    """Top-level scalars, then arrays of tables (all that a case file uses)."""
    lines = [f"{k} = {_value(v)}" for k, v in doc.items() if not isinstance(v, list)]
    for k, rows in doc.items():
        if isinstance(rows, list):
            for row in rows:
                lines += ["", f"[[{k}]]"] + [f"{f} = {_value(v)}" for f, v in row.items()]
    return "\n".join(lines) + "\n"


def write_case(tmp_path: Path, doc: Doc, name: str = "case.toml") -> Path:
    p = tmp_path / name
    p.write_text(to_toml(doc), encoding="utf-8")
    return p


def el(doc: Doc, eid: str) -> dict[str, Any]:
    for key in ("goal", "strategy", "solution", "context", "assumption", "justification"):
        for row in doc.get(key, []):
            if row["id"] == eid:
                return row  # type: ignore[no-any-return]
    raise KeyError(eid)


def test_the_base_case_is_well_formed(tmp_path: Path) -> None:
    case = gsn.load(write_case(tmp_path, base()))
    assert case.root == "G0"
    assert case.order() == ["G0", "S0", "G1", "Sn1", "G2", "Sn2", "C1", "A1", "J1"]
    assert case.elements["Sn1"].evidence == (gsn.Citation("EV-a", "TH.range"),)
    assert case.cited() == ["EV-a", "EV-b"]


# ------------------------------------------------------------------ every rule, one bad file each

Edit = Callable[[Doc], None]


def _add(key: str, row: dict[str, Any]) -> Edit:
    return lambda d: d.setdefault(key, []).append(row)


def _set(eid: str, **fields: Any) -> Edit:
    return lambda d: el(d, eid).update(fields)


def _drop(eid: str, field: str) -> Edit:
    return lambda d: el(d, eid).pop(field)


BAD: list[tuple[str, Edit, str, str]] = [
    # (rule, edit, element id named, words of the problem)
    ("unique ids", _add("context", {"id": "G1", "text": "dup"}), "G1", "duplicate id"),
    ("unique ids across kinds", _add("hazard", {"id": "S0", "text": "dup"}), "S0", "duplicate id"),
    ("exactly one root goal", _add("goal", {"id": "G9", "text": "loose", "supported_by": ["Sn2"]}),
     "G9", "more than one root goal"),
    ("a root exists", _set("G1", supported_by=["G0"]), "G0", "cycle"),
    ("no cycles", lambda d: (_set("G2", supported_by=["S1"])(d),
                             _add("strategy", {"id": "S1", "text": "back", "supported_by": ["G2"]})(d)),
     "G2", "SupportedBy cycle"),
    ("no self link", _set("G1", supported_by=["G1"]), "G1", "links to itself"),
    ("goal SupportedBy context not permitted", _set("G1", supported_by=["Sn1", "C1"]), "G1",
     "is not permitted"),
    ("strategy SupportedBy solution not permitted", _set("S0", supported_by=["G1", "G2", "Sn1"]),
     "S0", "strategy S0 SupportedBy solution Sn1 is not permitted"),
    ("strategy SupportedBy strategy not permitted",
     lambda d: (_set("S0", supported_by=["G1", "S1"])(d),
                _add("strategy", {"id": "S1", "text": "s", "supported_by": ["G2"]})(d)),
     "S0", "strategy S0 SupportedBy strategy S1 is not permitted"),
    ("goal InContextOf goal not permitted", _set("G1", in_context_of=["G2"]), "G1",
     "goal G1 InContextOf goal G2 is not permitted"),
    ("strategy InContextOf solution not permitted", _set("S0", in_context_of=["Sn1"]), "S0",
     "InContextOf solution Sn1 is not permitted"),
    ("solutions have no SupportedBy", _set("Sn1", supported_by=["G2"]), "Sn1",
     "only goals and strategies have SupportedBy"),
    ("contexts have no InContextOf", _set("C1", in_context_of=["A1"]), "C1",
     "only goals and strategies have InContextOf"),
    ("assumptions have no SupportedBy", _set("A1", supported_by=["G1"]), "A1",
     "only goals and strategies have SupportedBy"),
    ("only goals and strategies are undeveloped", _set("Sn1", undeveloped=True), "Sn1",
     "can be marked undeveloped"),
    ("every goal supported or undeveloped", _add("goal", {"id": "G3", "text": "bare"}), "G3",
     "neither supported"),
    ("every strategy supported or undeveloped", _drop("S0", "supported_by"), "S0", "neither supported"),
    ("undeveloped excludes support", _set("G1", undeveloped=True), "G1",
     "marked undeveloped but has SupportedBy"),
    ("links name existing elements", _set("G1", supported_by=["Sn7"]), "G1", "no element 'Sn7'"),
    ("no orphan context", _add("context", {"id": "C2", "text": "unused"}), "C2",
     "not the context of any"),
    ("no stray argument element", _add("solution", {"id": "Sn9", "text": "x", "evidence": ["EV-a"]}),
     "Sn9", "supports nothing"),
    ("solutions cite evidence", _set("Sn2", evidence=[]), "Sn2", "cites no evidence"),
    ("cited evidence is declared", _set("Sn2", evidence=["EV-zzz"]), "Sn2",
     "EV-zzz is not declared"),
    ("citations are well formed", _set("Sn2", evidence=["EV-b#"]), "Sn2", "not an evidence citation"),
    ("only solutions cite evidence", _set("G2", evidence=["EV-b"]), "G2", "only solutions cite"),
    ("catalogue kinds are known", lambda d: d["evidence"][0].update(kind="astrology"), "EV-a",
     "unknown kind"),
    ("catalogue ids are unique", _add("evidence", {"id": "EV-a", "kind": "prove", "text": "again"}),
     "EV-a", "duplicate evidence id"),
    ("requirements name hazards that exist", lambda d: d["requirement"][0].update(hazards=["H7"]),
     "SR1", "no hazard 'H7'"),
    ("requirements are argued by goals", lambda d: d["requirement"][0].update(claims=["S0"]),
     "SR1", "'S0' is not a goal"),
    ("every hazard is mitigated", _add("hazard", {"id": "H2", "text": "unmitigated"}), "H2",
     "mitigated by no requirement"),
    ("risks name elements that exist", _add("risk", {"id": "R1", "text": "r", "elements": ["G8"]}),
     "R1", "no element 'G8'"),
    ("unknown keys are errors", _set("G1", colour="red"), "G1", "unknown key"),
    ("text is required", _drop("G1", "text"), "G1", "missing"),
    ("ids hold no spaces", _set("G1", id="G 1"), "goal[1]", "must not hold spaces"),
]


@pytest.mark.parametrize(("rule", "edit", "eid", "problem"), BAD, ids=[b[0] for b in BAD])
def test_each_wellformedness_rule_rejects_its_bad_case(tmp_path: Path, rule: str, edit: Edit,
                                                       eid: str, problem: str) -> None:
    doc = copy.deepcopy(base())
    edit(doc)
    path = write_case(tmp_path, doc, "bad.toml")
    with pytest.raises(CaseError) as e:
        gsn.load(path)
    assert isinstance(e.value, InputError)
    line = str(e.value)
    assert line.startswith(f"{path}: "), line
    assert eid in (e.value.field or "") or eid in e.value.problem, line
    assert problem in line, line


@pytest.mark.parametrize(("text", "problem"), [
    ("schema = 1\ntitle = [", "not valid TOML"),
    ('schema = 2\ntitle = "t"\n[[goal]]\nid = "G0"\ntext = "x"\nundeveloped = true\n', "unsupported schema"),
    ('schema = 1\ntitle = "t"\n', "goal: missing"),
])
def test_unreadable_case_files_are_input_errors(tmp_path: Path, text: str, problem: str) -> None:
    p = tmp_path / "c.toml"
    p.write_text(text, encoding="utf-8")
    with pytest.raises(CaseError, match=problem):
        gsn.load(p)
    with pytest.raises(CaseError, match="no such file"):
        gsn.load(tmp_path / "absent.toml")


# ------------------------------------------------------------------ assessment


@pytest.fixture
def root(tmp_path: Path) -> Path:
    (tmp_path / "spec.toml").write_text("spec v1\n", encoding="utf-8")
    (tmp_path / "trace.bin").write_bytes(b"trace")
    return tmp_path


def rec(root: Path, rid: str, kind: str, verdict: str = "pass", **kw: Any) -> ev.Evidence:
    return ev.make(id=rid, kind=kind, command=["cageverify", kind], verdict=verdict, root=root,
                   about={"spec": "spec.toml"}, code=ev.CodeVersion(), packages=(), **kw)


def _checks(th_range: str = "pass") -> list[ev.Check]:
    return [ev.Check("TH.range", ev.Verdict(th_range), "" if th_range == "pass" else "TH.metric=8/5"),
            ev.Check("TH.continuity", ev.Verdict.FAIL, "TH.metric=8/5, left=1/5, right=0")]


def assess(root: Path, doc: Doc, records: list[ev.Evidence]) -> gsn.Assessment:
    case = gsn.load(write_case(root, doc))
    return gsn.assess(case, {r.id: r for r in records}, root)


def test_everything_supported_supports_the_root(root: Path) -> None:
    # EV-a's overall verdict is fail (another obligation is refuted), but the check cited passes
    a = assess(root, base(), [rec(root, "EV-a", "prove", "fail", checks=_checks()),
                              rec(root, "EV-b", "audit")])
    assert {k: v.state for k, v in a.nodes.items()} == dict.fromkeys(
        ["G0", "S0", "G1", "Sn1", "G2", "Sn2"], NodeState.SUPPORTED)
    assert a.unsupported() == []


def test_a_failed_check_fails_its_solution_and_every_claim_above_with_the_counterexample(root: Path) -> None:
    doc = base()
    el(doc, "Sn1")["evidence"] = ["EV-a#TH.continuity"]
    a = assess(root, doc, [rec(root, "EV-a", "prove", "fail", checks=_checks()), rec(root, "EV-b", "audit")])
    for eid in ("Sn1", "G1", "S0", "G0"):
        assert a.nodes[eid].state is NodeState.FAILED, eid
    assert a.nodes["G2"].state is NodeState.SUPPORTED
    assert "TH.metric=8/5, left=1/5, right=0" in a.nodes["Sn1"].reason()
    assert a.nodes["G0"].causes == ("Sn1",)
    assert [n.id for n in a.unsupported()] == ["G0", "S0", "G1", "Sn1"]


def test_a_failed_record_without_checks_shows_its_counterexample_figure(root: Path) -> None:
    a = assess(root, base(), [rec(root, "EV-a", "prove", checks=_checks()),
                              rec(root, "EV-b", "audit", "fail", figures={"counterexample": "step 12: gap -0.3"})])
    assert a.nodes["Sn2"].state is NodeState.FAILED
    assert "step 12: gap -0.3" in a.nodes["Sn2"].reason()


def test_an_absent_record_is_missing_and_never_supports(root: Path) -> None:
    a = assess(root, base(), [rec(root, "EV-a", "prove", checks=_checks())])
    assert a.nodes["Sn2"].state is NodeState.MISSING
    assert a.nodes["G0"].state is NodeState.MISSING
    assert a.evidence["EV-b"].state is ev.State.MISSING


def test_a_cited_check_the_record_lacks_is_missing(root: Path) -> None:
    doc = base()
    el(doc, "Sn1")["evidence"] = ["EV-a#TTC.range"]
    a = assess(root, doc, [rec(root, "EV-a", "prove", checks=_checks()), rec(root, "EV-b", "audit")])
    assert a.nodes["Sn1"].state is NodeState.MISSING
    assert "has no check 'TTC.range'" in a.nodes["Sn1"].reason()


def test_an_undeveloped_goal_is_not_supported_and_neither_is_its_parent(root: Path) -> None:
    doc = base()
    el(doc, "S0")["supported_by"].append("G3")
    doc["goal"].append({"id": "G3", "text": "sensors accurate", "undeveloped": True})
    a = assess(root, doc, [rec(root, "EV-a", "prove", checks=_checks()), rec(root, "EV-b", "audit")])
    assert a.nodes["G3"].state is NodeState.UNDEVELOPED
    assert a.nodes["G0"].state is NodeState.UNDEVELOPED
    assert a.nodes["G0"].causes == ("G3",)


def test_an_edited_spec_makes_the_claims_on_it_stale(root: Path) -> None:
    records = [rec(root, "EV-a", "prove", checks=_checks()), rec(root, "EV-b", "audit")]
    (root / "spec.toml").write_text("spec v2\n", encoding="utf-8")
    a = assess(root, base(), records)
    for eid in ("Sn1", "Sn2", "G1", "G2", "S0", "G0"):
        assert a.nodes[eid].state is NodeState.STALE, eid
    assert "spec spec.toml changed" in a.nodes["Sn1"].reason()


def test_the_worst_state_wins(root: Path) -> None:
    # Sn1 inconclusive, Sn2 failed: the root is failed
    a = assess(root, base(), [rec(root, "EV-a", "prove", checks=_checks("inconclusive")),
                              rec(root, "EV-b", "audit", "fail")])
    assert a.nodes["Sn1"].state is NodeState.INCONCLUSIVE
    assert a.nodes["G0"].state is NodeState.FAILED
    assert set(a.nodes["G0"].causes) == {"Sn1", "Sn2"}
    assert gsn.worst([NodeState.UNDEVELOPED, NodeState.MISSING, NodeState.STALE]) is NodeState.STALE


def test_a_record_of_the_wrong_kind_is_an_input_error(root: Path) -> None:
    with pytest.raises(ev.EvidenceError, match="expects audit"):
        assess(root, base(), [rec(root, "EV-a", "prove", checks=_checks()), rec(root, "EV-b", "prove")])


# ------------------------------------------------------------------ the real case


def test_the_bundled_safety_case_is_well_formed_and_cites_the_planned_evidence() -> None:
    case = gsn.load(REAL_CASE)
    assert case.root == "G0"
    assert "rear-end collisions" in case.elements["G0"].text
    for rid in ("EV-prove-kuutti2021", "EV-property-tests", "EV-mutation", "EV-naturalistic",
                "EV-adversarial", "EV-ncap", "EV-envelope", "EV-rss", "EV-train-ddpg_sc"):
        assert rid in case.cited(), rid
    assert {h.id for h in case.hazards} == {"H1", "H2", "H3"}
    cites = {str(c) for e in case.elements.values() for c in e.evidence}
    assert "EV-prove-kuutti2021#TH.continuity" in cites
    types = {e.type for e in case.elements.values()}
    assert types == set(gsn.ElementType)
    assert any(e.undeveloped for e in case.elements.values())


def test_the_bundled_case_cites_every_obligation_the_prover_decides() -> None:
    case = gsn.load(REAL_CASE)
    cited = {c.check for e in case.elements.values() for c in e.evidence
             if c.evidence == "EV-prove-kuutti2021"}
    ledger = json.loads((REPO / "proofs" / "kuutti2021" / "ledger.json").read_text(encoding="utf-8"))
    assert cited == {r["id"] for r in ledger["results"]}


def test_the_bundled_case_without_evidence_claims_nothing(tmp_path: Path) -> None:
    case = gsn.load(REAL_CASE)
    a = gsn.assess(case, {}, REPO)
    assert all(not n.supported for n in a.nodes.values())
    assert all(st.state is ev.State.MISSING for st in a.evidence.values())
