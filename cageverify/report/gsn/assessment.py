"""A GSN argument weighed against its evidence records: an element is supported only when
all of its support is, else it carries its state and the reasons (docs/gsn.md)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from cageverify import evidence as ev
from cageverify.report.gsn.model import Case, Citation, ElementType, NodeState, worst

_FROM_EVIDENCE = {ev.State.SUPPORTED: NodeState.SUPPORTED, ev.State.FAILED: NodeState.FAILED,
                  ev.State.STALE: NodeState.STALE, ev.State.MISSING: NodeState.MISSING,
                  ev.State.INCONCLUSIVE: NodeState.INCONCLUSIVE}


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


__all__ = ["Assessment", "CitationStatus", "NodeStatus", "assess", "kind_problem"]
