"""A safety-case file read as untrusted TOML into a :class:`~cageverify.report.gsn.model.Case`,
every problem a CaseError naming file and field (the format: docs/gsn.md)."""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from cageverify import evidence as ev
from cageverify.errors import InputError
from cageverify.io import decode_text, loads_toml, read_bytes
from cageverify.report.gsn.model import (
    SCHEMA,
    Case,
    CaseError,
    Citation,
    DomainParameter,
    Element,
    ElementType,
    EvidenceSpec,
    Hazard,
    Requirement,
    Risk,
)
from cageverify.report.gsn.structure import check_structure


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
    """Read and check a case file (the format: docs/gsn.md)."""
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


__all__ = ["MAX_CASE_BYTES", "load", "parse"]
