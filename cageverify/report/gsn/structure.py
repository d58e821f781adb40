"""The well-formedness of a GSN argument: the rules of GSN v3 and those a generated case
needs (docs/gsn.md), each broken rule a CaseError naming file and element."""

from __future__ import annotations

from cageverify.report.gsn.model import (
    ARGUMENT_TYPES,
    CONTEXTUAL_TYPES,
    IN_CONTEXT_OF,
    SUPPORTED_BY,
    Case,
    CaseError,
    ElementType,
)


def check_structure(case: Case) -> str:
    """Every GSN rule of docs/gsn.md; returns the root goal's id."""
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


__all__ = ["check_structure"]
