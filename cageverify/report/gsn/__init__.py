"""A GSN safety argument read from TOML, checked for well-formedness, and assessed.

The notation is the GSN Community Standard v3 core; the rules this package adds for a
generated case, how an argument is assessed against its evidence and the file format
(``reports/safety_case.toml`` is the real one): docs/gsn.md.

The modules: ``model`` (the argument as data), ``reading`` (a case file read as untrusted
TOML), ``structure`` (its well-formedness), ``assessment`` (the argument weighed against
the evidence); this package re-exports their public names.
"""

from __future__ import annotations

from cageverify.report.gsn.assessment import (
    Assessment,
    CitationStatus,
    NodeStatus,
    assess,
    kind_problem,
)
from cageverify.report.gsn.model import (
    ARGUMENT_TYPES,
    CONTEXTUAL_TYPES,
    IN_CONTEXT_OF,
    SCHEMA,
    SEVERITY,
    SUPPORTED_BY,
    Case,
    CaseError,
    Citation,
    DomainParameter,
    Element,
    ElementType,
    EvidenceSpec,
    Hazard,
    NodeState,
    Requirement,
    Risk,
    worst,
)
from cageverify.report.gsn.reading import MAX_CASE_BYTES, load, parse
from cageverify.report.gsn.structure import check_structure

__all__ = ["ARGUMENT_TYPES", "CONTEXTUAL_TYPES", "IN_CONTEXT_OF", "MAX_CASE_BYTES", "SCHEMA", "SEVERITY",
           "SUPPORTED_BY", "Assessment", "Case", "CaseError", "Citation", "CitationStatus", "DomainParameter",
           "Element", "ElementType", "EvidenceSpec", "Hazard", "NodeState", "NodeStatus", "Requirement", "Risk",
           "assess", "check_structure", "kind_problem", "load", "parse", "worst"]
