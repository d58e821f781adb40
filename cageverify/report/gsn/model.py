"""The GSN argument as data: element types and the links GSN v3 permits between them, the
case (elements, hazards, requirements, risks, domain, evidence catalogue) and the states
an element can stand in (docs/gsn.md)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import Enum
from pathlib import Path

from cageverify import evidence as ev
from cageverify.errors import InputError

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


__all__ = ["ARGUMENT_TYPES", "CONTEXTUAL_TYPES", "IN_CONTEXT_OF", "SCHEMA", "SEVERITY", "SUPPORTED_BY", "Case",
           "CaseError", "Citation", "DomainParameter", "Element", "ElementType", "EvidenceSpec", "Hazard",
           "NodeState", "Requirement", "Risk", "worst"]
