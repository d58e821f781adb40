"""A GSN safety argument read from TOML, checked for well-formedness, and assessed.

The notation is the GSN Community Standard v3 (SCSC-141C, 2021) core:
Goal, Strategy, Solution, Context, Assumption, Justification, the
*undeveloped* marker on goals and strategies, and the two relations:

=============  ==========================  =========================================
relation       from                        to
=============  ==========================  =========================================
SupportedBy    goal                        goal, strategy, solution
SupportedBy    strategy                    goal
InContextOf    goal, strategy              context, assumption, justification
=============  ==========================  =========================================

Solutions, contexts, assumptions and justifications have no outgoing links.
On top of the standard's rules this module requires what a *generated* case
needs: unique ids, exactly one root goal, no SupportedBy cycle, every goal and
strategy either supported or marked undeveloped (not both), no orphan
context, and every solution citing evidence declared in the case's catalogue.
Every problem is a :class:`CaseError` naming the file and the element id.

Assessment (:func:`assess`) never claims more than the evidence gives: a
solution is supported only if every record it cites is supported (and a cited
check passes); a goal or strategy only if all its SupportedBy children are;
anything undeveloped is not supported. An unsupported element carries its
state (the worst among its children: failed > stale > missing > inconclusive >
undeveloped) and the reasons, down to the counterexample of a refutation.

The file format (``reports/safety_case.toml`` is the real one)::

    schema = 1
    title = "..."
    system = "..."

    [[goal]]
    id = "G0"
    text = "The cage-protected controller avoids rear-end collisions ..."
    supported_by = ["S0"]
    in_context_of = ["C-ODD"]

    [[solution]]
    id = "Sn1"
    text = "z3 verdicts: range"
    evidence = ["EV-prove-kuutti2021#TH.range"]   # record id, optionally '#check'

    [[evidence]]                                   # the catalogue: what may be cited
    id = "EV-prove-kuutti2021"
    kind = "prove"
    text = "..."
    produce = "cageverify prove --evidence reports/evidence"

plus ``[[strategy]]``, ``[[context]]``, ``[[assumption]]``, ``[[justification]]``,
``[[hazard]]``, ``[[requirement]]``, ``[[risk]]`` and ``[[domain]]`` tables.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Any

from cageverify import evidence as ev
from cageverify.errors import InputError
from cageverify.io import decode_text, loads_toml, read_bytes

SCHEMA = 1


class CaseError(InputError):
    """A safety-case file that cannot be read or is not a well-formed GSN argument."""


class ElementType(Enum):
    GOAL = "goal"
    STRATEGY = "strategy"
    SOLUTION = "solution"
    CONTEXT = "context"
    ASSUMPTION = "assumption"
    JUSTIFICATION = "justification"


#: types that can be SupportedBy children / parents, and contextual types
ARGUMENT_TYPES = frozenset({ElementType.GOAL, ElementType.STRATEGY, ElementType.SOLUTION})
CONTEXTUAL_TYPES = frozenset({ElementType.CONTEXT, ElementType.ASSUMPTION, ElementType.JUSTIFICATION})

#: GSN v3 permitted SupportedBy targets, by source type
SUPPORTED_BY: Mapping[ElementType, frozenset[ElementType]] = {
    ElementType.GOAL: frozenset({ElementType.GOAL, ElementType.STRATEGY, ElementType.SOLUTION}),
    ElementType.STRATEGY: frozenset({ElementType.GOAL}),
}
#: GSN v3 permitted InContextOf targets, by source type
IN_CONTEXT_OF: Mapping[ElementType, frozenset[ElementType]] = {
    ElementType.GOAL: CONTEXTUAL_TYPES,
    ElementType.STRATEGY: CONTEXTUAL_TYPES,
}


class NodeState(Enum):
    """An element's standing once the evidence is weighed (worst first in :data:`SEVERITY`)."""

    SUPPORTED = "supported"
    FAILED = "failed"
    STALE = "stale"
    MISSING = "missing"
    INCONCLUSIVE = "inconclusive"
    UNDEVELOPED = "undeveloped"


SEVERITY = (NodeState.FAILED, NodeState.STALE, NodeState.MISSING, NodeState.INCONCLUSIVE,
            NodeState.UNDEVELOPED, NodeState.SUPPORTED)

_FROM_EVIDENCE = {ev.State.SUPPORTED: NodeState.SUPPORTED, ev.State.FAILED: NodeState.FAILED,
                  ev.State.STALE: NodeState.STALE, ev.State.MISSING: NodeState.MISSING,
                  ev.State.INCONCLUSIVE: NodeState.INCONCLUSIVE}


def worst(states: Sequence[NodeState]) -> NodeState:
    return min(states, key=SEVERITY.index) if states else NodeState.SUPPORTED


@dataclass(frozen=True)
class Citation:
    """A solution's reference to an evidence record, optionally to one named check in it."""

    evidence: str
    check: str | None = None

    def __str__(self) -> str:
        return self.evidence if self.check is None else f"{self.evidence}#{self.check}"


@dataclass(frozen=True)
class Element:
    id: str
    type: ElementType
    text: str
    supported_by: tuple[str, ...] = ()
    in_context_of: tuple[str, ...] = ()
    undeveloped: bool = False
    evidence: tuple[Citation, ...] = ()


@dataclass(frozen=True)
class Hazard:
    id: str
    text: str


@dataclass(frozen=True)
class Requirement:
    """A safety requirement: the hazards it mitigates and the claims (goals) that argue it."""

    id: str
    text: str
    hazards: tuple[str, ...]
    claims: tuple[str, ...]


@dataclass(frozen=True)
class Risk:
    """A residual risk the case records, with the elements that bear on it."""

    id: str
    text: str
    elements: tuple[str, ...] = ()


@dataclass(frozen=True)
class DomainParameter:
    """One row of the operating domain."""

    quantity: str
    range: str
    unit: str
    note: str = ""


@dataclass(frozen=True)
class EvidenceSpec:
    """A catalogue entry: an evidence id the case may cite, and how to produce it."""

    id: str
    kind: ev.Kind
    text: str
    produce: str = ""


@dataclass(frozen=True)
class Case:
    path: Path
    sha256: str
    title: str
    system: str
    elements: Mapping[str, Element]
    root: str
    hazards: tuple[Hazard, ...]
    requirements: tuple[Requirement, ...]
    risks: tuple[Risk, ...]
    domain: tuple[DomainParameter, ...]
    catalogue: Mapping[str, EvidenceSpec]

    def order(self) -> list[str]:
        """Argument elements depth-first from the root (children in their listed order),
        then the contextual elements in file order."""
        seen: list[str] = []

        def visit(eid: str) -> None:
            if eid in seen:
                return
            seen.append(eid)
            for c in self.elements[eid].supported_by:
                visit(c)

        visit(self.root)
        return seen + [e for e in self.elements if e not in seen]

    def parents(self) -> dict[str, list[str]]:
        out: dict[str, list[str]] = {e: [] for e in self.elements}
        for e in self.elements.values():
            for c in e.supported_by:
                out[c].append(e.id)
        return out

    def cited(self) -> list[str]:
        """Every evidence id cited by a solution, in first-cited order."""
        out: list[str] = []
        for eid in self.order():
            for c in self.elements[eid].evidence:
                if c.evidence not in out:
                    out.append(c.evidence)
        return out


# ------------------------------------------------------------------ reading


class _Table:
    """Typed access to one TOML table, every problem a CaseError naming file and field."""

    def __init__(self, source: Path, where: str, value: object,
                 required: Sequence[str], optional: Sequence[str]) -> None:
        self.source, self.where = source, where
        if not isinstance(value, dict):
            raise CaseError(source, where, f"must be a table, not {type(value).__name__}")
        for k in required:
            if k not in value:
                raise CaseError(source, f"{where}.{k}", "missing")
        unknown = sorted(set(value) - set(required) - set(optional))
        if unknown:
            raise CaseError(source, f"{where}.{unknown[0]}",
                            f"unknown key (allowed: {', '.join([*required, *optional])})")
        self.d: dict[str, Any] = value

    def str_(self, key: str, default: str | None = None) -> str:
        v = self.d.get(key, default)
        if not isinstance(v, str) or (default is None and not v.strip()):
            raise CaseError(self.source, f"{self.where}.{key}", "must be a non-empty string")
        return v

    def ids(self, key: str) -> tuple[str, ...]:
        v = self.d.get(key, [])
        if not isinstance(v, list) or not all(isinstance(x, str) and x for x in v):
            raise CaseError(self.source, f"{self.where}.{key}", "must be a list of ids (strings)")
        dup = next((x for x in v if v.count(x) > 1), None)
        if dup is not None:
            raise CaseError(self.source, f"{self.where}.{key}", f"{dup} is listed twice")
        return tuple(v)

    def bool_(self, key: str) -> bool:
        v = self.d.get(key, False)
        if not isinstance(v, bool):
            raise CaseError(self.source, f"{self.where}.{key}", "must be true or false")
        return v


_ELEMENT_KEYS: Mapping[ElementType, tuple[str, ...]] = {
    ElementType.GOAL: ("supported_by", "in_context_of", "undeveloped"),
    ElementType.STRATEGY: ("supported_by", "in_context_of", "undeveloped"),
    ElementType.SOLUTION: ("evidence",),
    ElementType.CONTEXT: (),
    ElementType.ASSUMPTION: (),
    ElementType.JUSTIFICATION: (),
}

#: why a key is refused on a type (GSN's rules, in words)
_REFUSED: Mapping[str, str] = {
    "supported_by": "only goals and strategies have SupportedBy links (GSN v3)",
    "in_context_of": "only goals and strategies have InContextOf links (GSN v3)",
    "undeveloped": "only goals and strategies can be marked undeveloped (GSN v3)",
    "evidence": "only solutions cite evidence",
}


def _parse_citation(source: Path, where: str, text: str) -> Citation:
    rec, sep, check = text.partition("#")
    if not rec or (sep and not check):
        raise CaseError(source, where, f"{text!r} is not an evidence citation (EV-id or EV-id#check)")
    return Citation(rec, check if sep else None)


#: the most a case file may be (the bundled one is about 30 kB)
MAX_CASE_BYTES = 4 * 2**20


def load(path: str | Path) -> Case:
    """Read and check a case file (see the module docstring for the format)."""
    path = Path(path)
    try:
        raw = read_bytes(path, max_bytes=MAX_CASE_BYTES)
        doc = loads_toml(decode_text(raw, path), path)
    except CaseError:
        raise
    except InputError as e:
        raise CaseError(e.source, e.field, e.problem) from None
    return parse(doc, path, hashlib.sha256(raw).hexdigest())


_TOP_KEYS = ("schema", "title", "system", "domain", "hazard", "requirement", "risk", "evidence",
             *(t.value for t in ElementType))


def parse(doc: Mapping[str, Any], path: Path, sha256: str = "") -> Case:
    """A case from decoded TOML (``path`` names it in errors)."""
    top = _Table(path, "", dict(doc), ("schema", "title", "goal"), _TOP_KEYS)
    if top.d["schema"] != SCHEMA:
        raise CaseError(path, "schema", f"unsupported schema {top.d['schema']!r} (this cageverify reads {SCHEMA})")

    def rows(key: str) -> list[object]:
        v = top.d.get(key, [])
        if not isinstance(v, list):
            raise CaseError(path, key, f"must be an array of tables ([[{key}]])")
        return v

    ids_seen: dict[str, str] = {}

    def where(row: object, key: str, i: int) -> str:
        """A row is named by its id when it has one, else by its position."""
        rid = row.get("id") if isinstance(row, dict) else None
        return rid if isinstance(rid, str) and rid and not any(c.isspace() for c in rid) else f"{key}[{i}]"

    def claim_id(t: _Table, kind: str) -> str:
        eid = t.str_("id")
        if any(c.isspace() for c in eid) or "#" in eid:
            raise CaseError(path, t.where, f"id {eid!r} must not hold spaces or '#'")
        if eid in ids_seen:
            raise CaseError(path, eid, f"duplicate id: already used by a {ids_seen[eid]}")
        ids_seen[eid] = kind
        return eid

    elements: dict[str, Element] = {}
    for etype in ElementType:
        allowed = _ELEMENT_KEYS[etype]
        for i, row in enumerate(rows(etype.value)):
            if isinstance(row, dict):
                for k in _REFUSED:
                    if k in row and k not in allowed:
                        eid = row.get("id", f"{etype.value}[{i}]")
                        raise CaseError(path, f"{eid}.{k}", f"{etype.value} {eid}: {_REFUSED[k]}")
            t = _Table(path, where(row, etype.value, i), row, ("id", "text"), allowed)
            eid = claim_id(t, etype.value)
            t.where = eid
            cites = tuple(_parse_citation(path, f"{eid}.evidence", c) for c in t.ids("evidence"))
            elements[eid] = Element(eid, etype, t.str_("text"), t.ids("supported_by"),
                                    t.ids("in_context_of"), t.bool_("undeveloped"), cites)

    hazards = []
    for i, row in enumerate(rows("hazard")):
        t = _Table(path, where(row, "hazard", i), row, ("id", "text"), ())
        hazards.append(Hazard(claim_id(t, "hazard"), t.str_("text")))
    requirements = []
    for i, row in enumerate(rows("requirement")):
        t = _Table(path, where(row, "requirement", i), row, ("id", "text", "hazards", "claims"), ())
        rid = claim_id(t, "requirement")
        t.where = rid
        requirements.append(Requirement(rid, t.str_("text"), t.ids("hazards"), t.ids("claims")))
    risks = []
    for i, row in enumerate(rows("risk")):
        t = _Table(path, where(row, "risk", i), row, ("id", "text"), ("elements",))
        rid = claim_id(t, "risk")
        t.where = rid
        risks.append(Risk(rid, t.str_("text"), t.ids("elements")))
    domain = []
    for i, row in enumerate(rows("domain")):
        t = _Table(path, f"domain[{i}]", row, ("quantity", "range", "unit"), ("note",))
        domain.append(DomainParameter(t.str_("quantity"), t.str_("range"), t.str_("unit", ""),
                                      t.str_("note", "")))
    catalogue: dict[str, EvidenceSpec] = {}
    for i, row in enumerate(rows("evidence")):
        t = _Table(path, where(row, "evidence", i), row, ("id", "kind", "text"), ("produce",))
        cid = t.str_("id")
        if not ev.ID_RE.match(cid):
            raise CaseError(path, f"evidence[{i}].id", f"{cid!r} is not an evidence id (EV-...)")
        if cid in catalogue:
            raise CaseError(path, cid, "duplicate evidence id in the catalogue")
        try:
            kind = ev.Kind(t.str_("kind"))
        except ValueError:
            raise CaseError(path, f"{cid}.kind", f"unknown kind {t.d['kind']!r} "
                            f"(known: {', '.join(k.value for k in ev.Kind)})") from None
        catalogue[cid] = EvidenceSpec(cid, kind, t.str_("text"), t.str_("produce", ""))

    case = Case(path=path, sha256=sha256, title=top.str_("title"), system=top.str_("system", ""),
                elements=elements, root="", hazards=tuple(hazards),
                requirements=tuple(requirements), risks=tuple(risks), domain=tuple(domain),
                catalogue=catalogue)
    root = check_structure(case)
    return Case(path=case.path, sha256=case.sha256, title=case.title, system=case.system,
                elements=case.elements, root=root, hazards=case.hazards,
                requirements=case.requirements, risks=case.risks, domain=case.domain,
                catalogue=case.catalogue)


# ------------------------------------------------------------------ well-formedness


def check_structure(case: Case) -> str:
    """Every GSN rule of the module docstring; returns the root goal's id."""
    src, els = case.path, case.elements

    # links name elements that exist, of the types GSN permits
    for e in els.values():
        for rel, targets, permitted in (("supported_by", e.supported_by, SUPPORTED_BY),
                                        ("in_context_of", e.in_context_of, IN_CONTEXT_OF)):
            for t in targets:
                if t not in els:
                    raise CaseError(src, f"{e.id}.{rel}", f"no element {t!r} in the case")
                ok = permitted.get(e.type, frozenset())
                tt = els[t].type
                if tt not in ok:
                    name = "SupportedBy" if rel == "supported_by" else "InContextOf"
                    allowed = ", ".join(sorted(x.value for x in ok)) or "nothing"
                    raise CaseError(src, f"{e.id}.{rel}",
                                    f"{e.type.value} {e.id} {name} {tt.value} {t} is not permitted "
                                    f"(GSN v3: a {e.type.value}'s {name} links go to {allowed})")
            if e.id in targets:
                raise CaseError(src, f"{e.id}.{rel}", f"{e.id} links to itself")

    # developed, or marked undeveloped, never both
    for e in els.values():
        if e.type in (ElementType.GOAL, ElementType.STRATEGY):
            if e.undeveloped and e.supported_by:
                raise CaseError(src, e.id, f"{e.type.value} {e.id} is marked undeveloped but has "
                                "SupportedBy links")
            if not e.undeveloped and not e.supported_by:
                raise CaseError(src, e.id, f"{e.type.value} {e.id} is neither supported (SupportedBy) "
                                "nor marked undeveloped")

    # no SupportedBy cycle (depth-first, colours)
    colour: dict[str, int] = {}

    def visit(eid: str, trail: list[str]) -> None:
        colour[eid] = 1
        for c in els[eid].supported_by:
            if colour.get(c) == 1:
                cycle = [*trail[trail.index(c):], c] if c in trail else [eid, c]
                raise CaseError(src, eid, f"SupportedBy cycle: {' -> '.join(cycle)}")
            if c not in colour:
                visit(c, [*trail, c])
        colour[eid] = 2

    for eid in els:
        if eid not in colour:
            visit(eid, [eid])

    # exactly one root, and it is a goal
    supported = {t for e in els.values() for t in e.supported_by}
    roots = [e for e in els.values() if e.type in ARGUMENT_TYPES and e.id not in supported]
    goal_roots = [e for e in roots if e.type is ElementType.GOAL]
    if not goal_roots:
        raise CaseError(src, "goal", "no root goal: every goal supports another element")
    if len(goal_roots) > 1:
        raise CaseError(src, goal_roots[1].id, "more than one root goal: "
                        f"{', '.join(e.id for e in goal_roots)} support nothing (one is required)")
    stray = [e for e in roots if e.type is not ElementType.GOAL]
    if stray:
        raise CaseError(src, stray[0].id, f"{stray[0].type.value} {stray[0].id} supports nothing "
                        "(only the root goal may stand alone)")

    # contextual elements are used
    used = {t for e in els.values() for t in e.in_context_of}
    for e in els.values():
        if e.type in CONTEXTUAL_TYPES and e.id not in used:
            raise CaseError(src, e.id, f"{e.type.value} {e.id} is not the context of any goal or "
                            "strategy (InContextOf)")

    # solutions cite declared evidence
    for e in els.values():
        if e.type is ElementType.SOLUTION:
            if not e.evidence:
                raise CaseError(src, f"{e.id}.evidence", f"solution {e.id} cites no evidence")
            for c in e.evidence:
                if c.evidence not in case.catalogue:
                    raise CaseError(src, f"{e.id}.evidence", f"evidence {c.evidence} is not declared "
                                    "in the case's [[evidence]] catalogue")

    # hazards, requirements, risks refer to what exists
    hazard_ids = {h.id for h in case.hazards}
    for r in case.requirements:
        if not r.hazards:
            raise CaseError(src, f"{r.id}.hazards", f"requirement {r.id} mitigates no hazard")
        for hz in r.hazards:
            if hz not in hazard_ids:
                raise CaseError(src, f"{r.id}.hazards", f"no hazard {hz!r} in the case")
        if not r.claims:
            raise CaseError(src, f"{r.id}.claims", f"requirement {r.id} is argued by no claim")
        for g in r.claims:
            if g not in els or els[g].type is not ElementType.GOAL:
                raise CaseError(src, f"{r.id}.claims", f"{g!r} is not a goal of the case")
    for h in case.hazards:
        if not any(h.id in r.hazards for r in case.requirements):
            raise CaseError(src, h.id, f"hazard {h.id} is mitigated by no requirement")
    for k in case.risks:
        for x in k.elements:
            if x not in els:
                raise CaseError(src, f"{k.id}.elements", f"no element {x!r} in the case")
    return goal_roots[0].id


# ------------------------------------------------------------------ assessment


@dataclass(frozen=True)
class CitationStatus:
    citation: Citation
    state: NodeState
    reason: str = ""


@dataclass(frozen=True)
class NodeStatus:
    """An element's state; ``reasons`` explain an unsupported one, ``causes`` name the
    solutions and undeveloped elements beneath it that are not supported."""

    id: str
    state: NodeState
    reasons: tuple[str, ...] = ()
    citations: tuple[CitationStatus, ...] = ()
    causes: tuple[str, ...] = ()

    @property
    def supported(self) -> bool:
        return self.state is NodeState.SUPPORTED

    def reason(self) -> str:
        return "; ".join(self.reasons)


@dataclass(frozen=True)
class Assessment:
    case: Case
    nodes: Mapping[str, NodeStatus]
    evidence: Mapping[str, ev.Status]      # every catalogue id, and every record in the folder
    records: Mapping[str, ev.Evidence]

    def unsupported(self) -> list[NodeStatus]:
        """Goals, strategies and solutions that are not supported, in argument order."""
        return [self.nodes[e] for e in self.case.order()
                if e in self.nodes and not self.nodes[e].supported]


def _cite(c: Citation, st: ev.Status, record: ev.Evidence | None) -> CitationStatus:
    if record is None or not st.current:
        return CitationStatus(c, _FROM_EVIDENCE[st.state], f"{c} {st.state.value}: {st.reason()}")
    if c.check is None:
        state = _FROM_EVIDENCE[st.state]
        return CitationStatus(c, state, "" if state is NodeState.SUPPORTED
                              else f"{c} {state.value}: {st.reason()}")
    chk = record.check(c.check)
    if chk is None:
        return CitationStatus(c, NodeState.MISSING, f"{c} missing: record {c.evidence} has no check "
                              f"{c.check!r}")
    if chk.verdict is ev.Verdict.PASS:
        return CitationStatus(c, NodeState.SUPPORTED)
    state = NodeState.FAILED if chk.verdict is ev.Verdict.FAIL else NodeState.INCONCLUSIVE
    detail = record.failure_detail(c.check)
    return CitationStatus(c, state, f"{c} {state.value}: verdict {chk.verdict.value}"
                          + (f": {detail}" if detail else ""))


def kind_problem(case: Case, rid: str, record: ev.Evidence) -> str | None:
    """Why a record cannot stand for the catalogue entry of its id (None: it can)."""
    spec = case.catalogue.get(rid)
    if spec is not None and record.kind is not spec.kind:
        return f"record is of kind {record.kind.value} but the case {case.path} expects {spec.kind.value}"
    return None


def assess(case: Case, records: Mapping[str, ev.Evidence], root: str | Path, *,
           hasher: ev.Hasher | None = None, corrupt: Mapping[str, str] | None = None) -> Assessment:
    """Weigh the argument against the records (by id) and the files now under ``root``.

    ``corrupt`` maps the id of a record file that could not be read to why; such a
    record counts as missing, its reason naming the problem. A record of another kind
    than the catalogue declares for its id is an EvidenceError (:func:`kind_problem`)."""
    h = hasher or ev.Hasher()
    for rid, rec in records.items():
        problem = kind_problem(case, rid, rec)
        if problem is not None:
            raise ev.EvidenceError(rid, "kind", problem)
    broken = dict(corrupt or {})
    statuses: dict[str, ev.Status] = {}
    for rid in [*case.catalogue, *sorted({*records, *broken})]:
        if rid in statuses:
            continue
        if rid in broken:
            statuses[rid] = ev.missing(rid, f"corrupt record: {broken[rid]}")
        else:
            statuses[rid] = (ev.status(records[rid], root, hasher=h) if rid in records
                             else ev.missing(rid))
    nodes: dict[str, NodeStatus] = {}

    def visit(eid: str) -> NodeStatus:
        if eid in nodes:
            return nodes[eid]
        e = case.elements[eid]
        if e.type is ElementType.SOLUTION:
            cites = tuple(_cite(c, statuses[c.evidence], records.get(c.evidence)) for c in e.evidence)
            state = worst([c.state for c in cites])
            ns = NodeStatus(eid, state, tuple(c.reason for c in cites if c.reason), cites,
                            () if state is NodeState.SUPPORTED else (eid,))
        elif e.undeveloped:
            ns = NodeStatus(eid, NodeState.UNDEVELOPED,
                            (f"{e.type.value} {eid} is undeveloped: nothing supports it yet",), (), (eid,))
        else:
            kids = [visit(c) for c in e.supported_by]
            state = worst([k.state for k in kids])
            bad = [k for k in kids if not k.supported]
            causes: list[str] = []
            for k in bad:
                causes += [x for x in k.causes if x not in causes]
            ns = NodeStatus(eid, state, tuple(f"{k.id} {k.state.value}" for k in bad), (), tuple(causes))
        nodes[eid] = ns
        return ns

    visit(case.root)
    return Assessment(case, nodes, statuses, dict(records))
