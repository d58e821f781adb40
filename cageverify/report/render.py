"""The safety-case PDF, laid out with ReportLab's platypus; the same inputs give the same bytes.

Determinism: the document is built with ``invariant=1`` (ReportLab's fixed
creation date and document id), fixed metadata (title, author, creator,
producer, subject holding the case digest), only the standard Type 1 fonts
(nothing embedded or subset), content ordered by the argument and by evidence
id, no time of day, no absolute path, and the evidence manifest attached as an
embedded file whose bytes are canonical JSON.
"""

from __future__ import annotations

import io
import json
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

from reportlab.platypus import Flowable

from cageverify.report.gsn import Assessment
from cageverify.report.layout import MANIFEST_NAME, Attachment, CaseDocument
from cageverify.report.sections import FigureRef, Meta, sections

if TYPE_CHECKING:
    from cageverify.report.provenance import Provenance


def manifest(assessment: Assessment, digest: str, record_sha: Mapping[str, str],
             provenance: Provenance | None = None) -> bytes:
    """The evidence manifest embedded in the PDF: every record, its file's SHA-256, its state;
    the commit the evidence comes from and the issue date."""
    doc: dict[str, Any] = {
        "schema": 1,
        "case": {"path": assessment.case.path.name, "sha256": assessment.case.sha256},
        "digest": digest,
        "root": {"id": assessment.case.root, "state": assessment.nodes[assessment.case.root].state.value},
        "evidence": [{"id": rid, "record_sha256": record_sha.get(rid), "state": st.state.value,
                      "reasons": list(st.reasons)}
                     for rid, st in sorted(assessment.evidence.items())],
        "elements": {eid: ns.state.value for eid, ns in sorted(assessment.nodes.items())},
    }
    if provenance is not None:
        doc["provenance"] = {"commit": provenance.commit, "commit_date": provenance.date,
                             "issue_date": provenance.issue_date, "problems": list(provenance.problems)}
    return (json.dumps(doc, sort_keys=True, indent=2) + "\n").encode()


def render(a: Assessment, meta: Meta, figs: Sequence[FigureRef]) -> tuple[bytes, int]:
    """The PDF bytes and its page count."""
    buf = io.BytesIO()
    doc = CaseDocument(buf, a.case.title, f"safety case digest {meta.digest}")
    story: list[Flowable] = [Attachment(MANIFEST_NAME, meta.manifest,
                                     "cageverify evidence manifest: records, SHA-256s, states")]
    sections(story, a, meta, figs)
    doc.build(story)
    return buf.getvalue(), doc.page


__all__ = ["MANIFEST_NAME", "FigureRef", "Meta", "manifest", "render"]
