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
import shlex
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from reportlab.lib import colors
from reportlab.lib.pagesizes import A4, landscape
from reportlab.lib.styles import ParagraphStyle, getSampleStyleSheet
from reportlab.lib.utils import ImageReader
from reportlab.pdfbase.pdfdoc import PDFArray, PDFDictionary, PDFName, PDFStream, PDFString
from reportlab.platypus import (
    BaseDocTemplate,
    CondPageBreak,
    Flowable,
    Frame,
    Image,
    KeepTogether,
    NextPageTemplate,
    PageBreak,
    PageTemplate,
    Paragraph,
    Spacer,
    Table,
    TableStyle,
)

from cageverify import __version__
from cageverify import evidence as ev
from cageverify.report import diagrams as dg
from cageverify.report.gsn import (
    CONTEXTUAL_TYPES,
    Assessment,
    ElementType,
    NodeState,
    NodeStatus,
    worst,
)
from cageverify.report.text import latin, para

if TYPE_CHECKING:
    from cageverify.report.provenance import Provenance

MARGIN = 46.0  # [pt]
MANIFEST_NAME = "evidence-manifest.json"
#: evidence text longer than this is cut in a table cell, in full in the annex
CELL_CHARS = 300

_STATE_COLOUR = {s.value: dg.STROKE[s].hexval()[2:] for s in NodeState}


@dataclass(frozen=True)
class FigureRef:
    """A figure to include: the record it belongs to, the image, its caption."""

    evidence: str
    path: Path      # absolute, for reading
    rel: str        # relative to the root, for showing
    caption: str
    current: bool   # its hash is the recorded one


@dataclass(frozen=True)
class Meta:
    """What the identification section shows besides the assessment."""

    case_rel: str
    evidence_rel: str
    digest: str
    provenance: Provenance
    manifest: bytes
    regenerate: Mapping[str, str] = field(default_factory=dict)  # record id -> the command that (re)makes it
    listed: Mapping[str, int] = field(default_factory=dict)  # digest list -> how many files it names


class Annex:
    """Evidence text too long for a table cell: the cell shows its start and points here;
    the annex at the end of the document gives it in full (identical texts share a note)."""

    def __init__(self, limit: int = CELL_CHARS) -> None:
        self.limit = limit
        self.notes: list[tuple[str, str]] = []  # (where it was cut, the full text)
        self._number: dict[str, int] = {}

    def clip(self, text: str, where: str) -> str:
        """``text`` as paragraph markup, cut after ``limit`` characters with a pointer to its note."""
        if len(text) <= self.limit:
            return para(text)
        n = self._number.get(text)
        if n is None:
            self.notes.append((where, text))
            n = self._number[text] = len(self.notes)
        cut = text[:self.limit].rsplit(" ", 1)[0] if " " in text[:self.limit] else text[:self.limit]
        return (f"{para(cut)} ... <i>[{len(text) - len(cut)} more characters: "
                f"annex note A{n}]</i>")

    def cell(self, text: str, where: str, style: str = "cell") -> Paragraph:
        return Paragraph(self.clip(text, where), S[style])


def _styles() -> dict[str, ParagraphStyle]:
    ss = getSampleStyleSheet()
    body = ParagraphStyle("body", parent=ss["BodyText"], fontName="Helvetica", fontSize=8.5,
                          leading=10.5, spaceAfter=3)
    return {
        "title": ParagraphStyle("title", parent=ss["Title"], fontSize=17, leading=21),
        "h1": ParagraphStyle("h1", parent=ss["Heading1"], fontSize=13, leading=16, spaceBefore=8,
                             spaceAfter=5),
        "h2": ParagraphStyle("h2", parent=ss["Heading2"], fontSize=10.5, leading=13, spaceBefore=6,
                             spaceAfter=3),
        "body": body,
        "cell": ParagraphStyle("cell", parent=body, fontSize=7, leading=8.4, spaceAfter=0),
        "mono": ParagraphStyle("mono", parent=body, fontName="Courier", fontSize=6.3, leading=7.6,
                               spaceAfter=0),
        "caption": ParagraphStyle("caption", parent=body, fontName="Helvetica-Oblique", fontSize=7.5,
                                  leading=9),
    }


S = _styles()


def _state(state: str, label: str | None = None) -> str:
    """A state as coloured bold markup (``label`` instead of the state's name)."""
    text = para(label if label is not None else state.upper())
    return f'<font color="#{_STATE_COLOUR.get(state, "000000")}"><b>{text}</b></font>'


def _cell(text: str, style: str = "cell") -> Paragraph:
    return Paragraph(para(text), S[style])


def _mcell(markup: str) -> Paragraph:
    return Paragraph(markup, S["cell"])


def _table(rows: Sequence[Sequence[Any]], widths: Sequence[float], header: bool = True) -> Table:
    data = [[c if isinstance(c, Flowable) else _cell(str(c)) for c in r] for r in rows]
    t = Table(data, colWidths=list(widths), repeatRows=1 if header else 0, hAlign="LEFT")
    style: list[Any] = [("GRID", (0, 0), (-1, -1), 0.3, colors.HexColor("#999999")),
             ("VALIGN", (0, 0), (-1, -1), "TOP"),
             ("LEFTPADDING", (0, 0), (-1, -1), 3), ("RIGHTPADDING", (0, 0), (-1, -1), 3),
             ("TOPPADDING", (0, 0), (-1, -1), 1.5), ("BOTTOMPADDING", (0, 0), (-1, -1), 1.5)]
    if header:
        style.append(("BACKGROUND", (0, 0), (-1, 0), colors.HexColor("#e8e8f0")))
    t.setStyle(TableStyle(style))
    return t


class _Attach(Flowable):
    """Attaches a file to the document (PDF embedded file, catalog /Names /EmbeddedFiles)."""

    def __init__(self, name: str, data: bytes, description: str) -> None:
        super().__init__()
        self.name, self.data, self.description = name, data, description

    def wrap(self, aw: float, ah: float) -> tuple[float, float]:
        return 0.0, 0.0

    def draw(self) -> None:
        doc = vars(self.canv)["_doc"]  # the canvas's PDFDocument: ReportLab has no public handle
        stream = PDFStream(PDFDictionary({"Type": PDFName("EmbeddedFile"),
                                          "Params": PDFDictionary({"Size": len(self.data)})}),
                           content=self.data)
        spec = PDFDictionary({"Type": PDFName("Filespec"), "F": PDFString(self.name),
                              "UF": PDFString(self.name), "Desc": PDFString(self.description),
                              "EF": PDFDictionary({"F": doc.Reference(stream)})})
        tree = PDFDictionary({"Names": PDFArray([PDFString(self.name), doc.Reference(spec)])})
        doc.Catalog.Names = PDFDictionary({"EmbeddedFiles": tree})


class _Doc(BaseDocTemplate):
    """Two page templates (portrait body, landscape diagrams) and an outline of headings."""

    def __init__(self, buf: io.BytesIO, title: str, subject: str) -> None:
        super().__init__(buf, pagesize=A4, title=latin(title), author="cageverify",
                         subject=latin(subject), creator=f"cageverify {__version__}",
                         producer=f"cageverify {__version__} (ReportLab)",
                         keywords=["safety case", "GSN", "virtual safety cage"], invariant=1,
                         leftMargin=MARGIN, rightMargin=MARGIN, topMargin=MARGIN,
                         bottomMargin=MARGIN)
        self.footer = latin(f"{title} - case digest {subject[-64:][:16]}")
        pw, ph = A4
        lw, lh = landscape(A4)
        self.addPageTemplates([
            PageTemplate("body", [Frame(MARGIN, MARGIN, pw - 2 * MARGIN, ph - 2 * MARGIN, id="f")],
                         onPage=self._decorate, pagesize=A4),
            PageTemplate("wide", [Frame(MARGIN, MARGIN, lw - 2 * MARGIN, lh - 2 * MARGIN, id="w")],
                         onPage=self._decorate, pagesize=landscape(A4)),
        ])
        self._heading_no = 0

    def _decorate(self, canv: Any, doc: Any) -> None:
        canv.saveState()
        canv.setFont("Helvetica", 6.5)
        w = canv._pagesize[0]
        canv.drawString(MARGIN, MARGIN / 2, self.footer)
        canv.drawRightString(w - MARGIN, MARGIN / 2, f"page {doc.page}")
        canv.restoreState()

    def afterFlowable(self, flowable: Flowable) -> None:
        if isinstance(flowable, Paragraph) and flowable.style.name in ("h1", "h2"):
            self._heading_no += 1
            key = f"h{self._heading_no}"
            self.canv.bookmarkPage(key)
            self.canv.addOutlineEntry(flowable.getPlainText(), key,
                                      level=0 if flowable.style.name == "h1" else 1, closed=True)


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


# ------------------------------------------------------------------ sections


def _h1(story: list[Flowable], text: str) -> None:
    story.append(CondPageBreak(80))
    story.append(Paragraph(para(text), S["h1"]))


def _h2(story: list[Flowable], text: str) -> None:
    story.append(CondPageBreak(110))
    story.append(Paragraph(para(text), S["h2"]))


def _p(story: list[Flowable], markup: str) -> None:
    story.append(Paragraph(markup, S["body"]))


def _summary(a: Assessment, meta: Meta) -> list[Flowable]:
    c = a.case
    root = a.nodes[c.root]
    out: list[Flowable] = [Paragraph(para(c.title), S["title"])]
    if c.system:
        out.append(Paragraph(para(c.system), S["body"]))
    verdict = ("is <b>SUPPORTED</b> by the current evidence" if root.supported else
               f"is <b>NOT SUPPORTED</b> by the current evidence (state {_state(root.state.value)})")
    out.append(Paragraph(f"Issue date: <b>{para(_issue(meta.provenance))}</b>.", S["body"]))
    out.append(Paragraph(f"Root claim <b>{para(c.root)}</b>: {para(c.elements[c.root].text)} "
                         f"&mdash; {verdict}.", S["body"]))
    arg = [e for e in c.order() if c.elements[e].type not in CONTEXTUAL_TYPES]
    counts: dict[str, int] = {}
    for e in arg:
        s = a.nodes[e].state.value
        counts[s] = counts.get(s, 0) + 1
    ecounts: dict[str, int] = {}
    for st in a.evidence.values():
        ecounts[st.state.value] = ecounts.get(st.state.value, 0) + 1
    out.append(Paragraph(
        f"Argument elements: {len(arg)} ("
        + ", ".join(f"{n} {_state(s)}" for s, n in sorted(counts.items())) + "). Evidence records: "
        + f"{len(a.evidence)} (" + ", ".join(f"{n} {_state(s)}" for s, n in sorted(ecounts.items()))
        + "). This document claims nothing beyond what each record supports at build time: "
        "every hash is recomputed, and a claim is supported only when all of its support is.",
        S["body"]))
    return out


def _issue(prov: Provenance) -> str:
    if prov.issue_date is not None and prov.commit is not None:
        return f"{prov.issue_date} (the date of commit {prov.commit[:12]}, from which all the evidence comes)"
    return "none: the evidence does not come from one clean commit (section 1)"


def _identification(story: list[Flowable], a: Assessment, meta: Meta, annex: Annex) -> None:
    _h1(story, "1 Identification")
    prov = meta.provenance
    rows: list[list[Any]] = [
        ["item", "value"],
        ["issue date", _cell(prov.issue_date or "none")],
        ["evidence from commit", _cell(f"{prov.commit} of {prov.date}" if prov.commit and prov.date
                                       else (prov.commit or "no single commit"), "mono")],
        *[["provenance problem", annex.cell(x, "provenance")] for x in prov.problems],
        ["safety-case file", _cell(meta.case_rel)],
        ["case file SHA-256", _cell(a.case.sha256, "mono")],
        ["case digest (SHA-256 over the case file and every evidence record)", _cell(meta.digest, "mono")],
        ["evidence folder", _cell(meta.evidence_rel)],
        # no "code version at build": the PDF is committed, and could not name the commit holding it;
        # each record names the code it ran on
        ["generated by", f"cageverify {__version__}"],
        ["embedded manifest", f"{MANIFEST_NAME} (PDF attachment)"],
    ]
    story.append(_table(rows, [170, 333]))
    _h2(story, "Configuration fingerprints")
    _p(story, "Every file or folder an evidence record is about, with the hash it was recorded with "
              "and the hash now. A differing hash makes the record stale.")
    seen: dict[tuple[str, str, str], list[str]] = {}
    now: dict[str, str] = {}
    for rid, rec in sorted(a.records.items()):
        st = a.evidence[rid]
        changed = {ch.path: ch.current for ch in st.changes}
        for role, fp in sorted(rec.about.items()):
            seen.setdefault((fp.path, role, fp.sha256), []).append(rid)
            cur = changed.get(fp.path, fp.sha256)
            now[f"{fp.path}|{fp.sha256}"] = cur if cur is not None else "absent"
    if not seen:
        _p(story, "No evidence record is present, so nothing is fingerprinted yet.")
        return
    frows: list[list[Any]] = [["path (role)", "recorded SHA-256 / now", "records"]]
    for (path, role, sha), rids in sorted(seen.items()):
        cur = now[f"{path}|{sha}"]
        mark = "" if cur == sha else f'<br/><font color="#b01818">now {para(cur)}</font>'
        frows.append([_cell(f"{path} ({role})"), _mcell(f'<font name="Courier" size="6.3">'
                                                      f"{para(sha)}{mark}</font>"),
                      _cell(", ".join(rids))])
    story.append(_table(frows, [140, 253, 110]))


def _domain(story: list[Flowable], a: Assessment) -> None:
    c = a.case
    _h1(story, "2 Operating domain and assumptions")
    if c.domain:
        rows: list[list[Any]] = [["quantity", "range", "unit", "note"]]
        rows += [[d.quantity, d.range, d.unit, d.note] for d in c.domain]
        story.append(_table(rows, [130, 90, 50, 233]))
    used: dict[str, list[str]] = {}
    for e in c.elements.values():
        for x in e.in_context_of:
            used.setdefault(x, []).append(e.id)
    for etype, title in ((ElementType.CONTEXT, "Contexts"), (ElementType.ASSUMPTION, "Assumptions"),
                         (ElementType.JUSTIFICATION, "Justifications")):
        els = [e for e in c.elements.values() if e.type is etype]
        if not els:
            continue
        _h2(story, title)
        rows = [["id", "statement", "in context of"]]
        rows += [[e.id, e.text, ", ".join(used.get(e.id, []))] for e in els]
        story.append(_table(rows, [60, 343, 100]))
    if any(e.type is ElementType.ASSUMPTION for e in c.elements.values()):
        _p(story, "Assumptions are unsubstantiated by definition (GSN): nothing in this case "
                  "supports them, and each is carried to the residual risks.")


def _hazards(story: list[Flowable], a: Assessment) -> None:
    c = a.case
    _h1(story, "3 Hazards")
    rows: list[list[Any]] = [["id", "hazard", "mitigated by"]]
    for h in c.hazards:
        rows.append([h.id, h.text, ", ".join(r.id for r in c.requirements if h.id in r.hazards)])
    story.append(_table(rows, [40, 363, 100]))


def _claim_state(a: Assessment, ids: Sequence[str]) -> NodeState:
    return worst([a.nodes[g].state for g in ids if g in a.nodes])


def _requirements(story: list[Flowable], a: Assessment) -> None:
    c = a.case
    _h1(story, "4 Safety requirements")
    rows: list[list[Any]] = [["id", "requirement", "hazards", "claims", "state"]]
    for r in c.requirements:
        rows.append([r.id, r.text, ", ".join(r.hazards), ", ".join(r.claims),
                     _mcell(_state(_claim_state(a, r.claims).value))])
    story.append(_table(rows, [36, 269, 55, 70, 73]))


def _diagrams(story: list[Flowable], a: Assessment) -> None:
    lw, lh = landscape(A4)
    story.append(NextPageTemplate("wide"))
    story.append(PageBreak())
    story.append(Paragraph("5 The argument: diagrams", S["h1"]))
    _p(story, "GSN Community Standard v3 notation: goal (rectangle), strategy (parallelogram), "
              "solution (circle), context (rounded rectangle), assumption (oval, A), justification "
              "(oval, J), undeveloped (hollow diamond); SupportedBy filled arrowheads, InContextOf "
              "hollow ones. Each goal, strategy and solution is tinted by its state: "
              + ", ".join(_state(s.value) for s in NodeState) + ".")
    avail_w, avail_h = lw - 2 * MARGIN, lh - 2 * MARGIN - 60
    for d in dg.diagrams(a.case, a, avail_w, avail_h):
        story.append(CondPageBreak(d.drawing.height + 30))
        story.append(d.drawing)
        story.append(Paragraph(
            para(f"Diagram {d.number}: the argument from {d.root}" + ("" if d.scale >= 1 else
                 f" (drawn at {d.scale:.0%})")), S["caption"]))
        story.append(Spacer(1, 8))
    story.append(NextPageTemplate("body"))
    story.append(PageBreak())


def _argument_table(story: list[Flowable], a: Assessment, annex: Annex) -> None:
    c = a.case
    _h1(story, "6 The argument: table")
    rows: list[list[Any]] = [["id", "type", "statement", "state", "support / reason"]]
    for eid in c.order():
        e = c.elements[eid]
        if e.type in CONTEXTUAL_TYPES:
            continue
        ns = a.nodes.get(eid)
        links = list(e.supported_by)
        if e.type is ElementType.SOLUTION:
            links = [str(x) for x in e.evidence]
        support = ("supported by " + ", ".join(links)) if links else ""
        if e.in_context_of:
            support += ("; " if support else "") + "in context of " + ", ".join(e.in_context_of)
        reason = "" if ns is None or ns.supported else _node_reason(a, ns, annex)
        if ns is not None and ns.causes and e.type is not ElementType.SOLUTION and not e.undeveloped:
            reason += "<br/>because of: " + annex.clip(", ".join(ns.causes), f"the argument, {eid}")
        state = _state(ns.state.value) if ns is not None else "-"
        rows.append([_cell(eid), e.type.value, e.text, _mcell(state),
                     _mcell("<br/>".join(x for x in (para(support), reason) if x))])
    story.append(_table(rows, [38, 42, 182, 66, 175]))


def _node_reason(a: Assessment, ns: NodeStatus, annex: Annex) -> str:
    """Why an element is not supported, as markup; a solution's reason quotes each cited record's,
    so that a long one has a single note in the annex wherever it is shown."""
    where = f"the argument, {ns.id}"
    if not ns.citations:
        return annex.clip(ns.reason(), where)
    parts = []
    for cs in ns.citations:
        if not cs.reason:
            continue
        st = a.evidence.get(cs.citation.evidence)
        head = f"{cs.citation} {cs.state.value}: "
        if st is not None and cs.reason == head + st.reason():
            parts.append(para(head) + annex.clip(st.reason(), f"record {st.id}"))
        else:
            parts.append(annex.clip(cs.reason, where))
    return "; ".join(parts)


def _kv(rows: Sequence[tuple[str, Any]]) -> Table:
    return _table([[k, v] for k, v in rows], [95, 408], header=False)


def _evidence(story: list[Flowable], a: Assessment, meta: Meta, annex: Annex) -> None:
    c = a.case
    _h1(story, "7 Evidence and provenance")
    _p(story, f"Records are read from <b>{para(meta.evidence_rel)}</b>, one JSON file per run. For each: "
              "what ran, with which versions and code, its verdict and figures, what it produced and "
              "what it was about, each with its SHA-256, and the command that re-checks it.")
    for rid in [*c.catalogue, *[r for r in sorted(a.evidence) if r not in c.catalogue]]:
        st = a.evidence[rid]
        spec = c.catalogue.get(rid)
        rec = a.records.get(rid)
        block: list[Flowable] = []
        title = rec.title if rec is not None and rec.title else (spec.text if spec else "")
        block.append(Paragraph(f"{para(rid)} &mdash; {annex.clip(title, f'record {rid}, title')}", S["h2"]))
        where = f"record {rid}"
        state = _state(st.state.value) + (f": {annex.clip(st.reason(), where)}" if st.reasons else "")
        regen = meta.regenerate.get(rid, "")
        if rec is None:
            rows: list[tuple[str, Any]] = [("state", _mcell(state))]
            if spec is not None:
                rows += [("kind", spec.kind.value), ("what it will show", spec.text)]
            if regen:
                rows.append(("produce with", annex.cell(regen, where, "mono")))
            block.append(_kv(rows))
            story.append(KeepTogether(block))
            continue
        rows = [("state", _mcell(state)), ("kind", rec.kind.value), ("verdict", rec.verdict.value),
                ("command", annex.cell(_argv(rec.run.command), where, "mono")),
                ("recheck", annex.cell(_argv(rec.recheck), where, "mono")),
                ("versions", annex.cell(f"cageverify {rec.run.cageverify}, Python {rec.run.python}; "
                                        + ", ".join(f"{k} {v}" for k, v in sorted(rec.run.packages.items())),
                                        where)),
                ("code version", _cell(rec.run.code.describe(), "mono"))]
        if rec.budgets:
            rows.append(("budgets", annex.cell(json.dumps(rec.budgets, sort_keys=True, separators=(", ", ": ")),
                                               where, "mono")))
        if not rec.reproducible:
            rows.append(("reproducible", _mcell(_state("inconclusive", "NO") + ": a wall-clock guard cut a "
                                                "verdict short, so a re-run need not give the same result")))
        if rec.created:
            rows.append(("created", annex.cell(rec.created, where)))
        if st.state in (ev.State.MISSING, ev.State.STALE) and regen:
            rows.append(("regenerate with", annex.cell(regen, where, "mono")))
        if spec is None:
            rows.append(("note", "not declared in the case's catalogue: cited by no claim"))
        block.append(_kv(rows))
        story.append(KeepTogether(block))
        if rec.artefacts or rec.about:
            changed = {(ch.role, ch.path): ch for ch in st.changes}
            frows: list[list[Any]] = [["artefact / about", "SHA-256 (recorded)", "now"]]
            for art in rec.artefacts:
                ch = changed.get(("artefact", art.path))
                label = art.path
                if art.lists:
                    n = meta.listed.get(art.path)
                    label += (f" (digest list of {n} files not kept in the repository; each one present is "
                              "checked against its digest)" if n is not None else " (digest list)")
                frows.append([annex.cell(label, where), _cell(art.sha256, "mono"), _now(ch)])
            for role, fp in sorted(rec.about.items()):
                ch = changed.get((role, fp.path))
                frows.append([annex.cell(f"{role}: {fp.path}", where), _cell(fp.sha256, "mono"), _now(ch)])
            listed = [ch for ch in st.changes if ch.role == "listed"]
            for ch in listed[:20]:
                frows.append([annex.cell(f"{ch.path} (listed in {ch.listed_in})", where), _cell(ch.recorded, "mono"),
                              _now(ch)])
            if len(listed) > 20:
                frows.append([_cell(f"... and {len(listed) - 20} more listed files changed"), "", ""])
            story.append(_table(frows, [170, 253, 80]))
        if rec.checks:
            crows: list[list[Any]] = [["check", "verdict", "detail"]]
            crows += [[annex.cell(x.name, where), x.verdict.value, annex.cell(x.detail, f"{where}, check {x.name}")]
                      for x in rec.checks]
            story.append(Spacer(1, 3))
            story.append(_table(crows, [140, 55, 308]))
        if rec.figures:
            grows: list[list[Any]] = [["figure", "value"]]
            grows += [[annex.cell(k, where), annex.cell(_fmt(v), f"{where}, figure {k}")]
                      for k, v in rec.figures.items()]
            story.append(Spacer(1, 3))
            story.append(_table(grows, [200, 303]))
        for t in rec.tables:
            story.append(Spacer(1, 3))
            story.append(Paragraph(annex.clip(t.title, where), S["caption"]))
            n = max(1, len(t.columns))
            story.append(_table([[annex.cell(c, where) for c in t.columns],
                                 *[[annex.cell(_fmt(v), f"{where}, table {t.title}") for v in r] for r in t.rows]],
                                [503 / n] * n))


def _now(ch: ev.Change | None) -> Any:
    if ch is None:
        return _mcell(_state("supported", "unchanged"))
    if ch.current is None:
        return _mcell(_state("missing", "absent"))
    return _mcell(_state("stale", "changed") + f'<br/><font name="Courier" size="5.5">'
                  f"{ch.current}</font>")


def _fmt(v: ev.Figure) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def _traceability(story: list[Flowable], a: Assessment) -> None:
    c = a.case
    _h1(story, "8 Traceability: requirement to evidence")
    rows: list[list[Any]] = [["requirement", "claims", "solutions", "evidence", "state"]]
    for r in c.requirements:
        sols: list[str] = []
        cites: list[str] = []

        def walk(eid: str, sols: list[str] = sols, cites: list[str] = cites) -> None:
            e = c.elements[eid]
            if e.type is ElementType.SOLUTION and eid not in sols:
                sols.append(eid)
                cites.extend(str(x) for x in e.evidence if str(x) not in cites)
            for k in e.supported_by:
                walk(k)

        for g in r.claims:
            walk(g)
        ev_markup = "<br/>".join(
            f"{para(x)} {_state(_cite_state(a, x))}" for x in cites) or "none (undeveloped)"
        rows.append([r.id, ", ".join(r.claims), ", ".join(sols), _mcell(ev_markup),
                     _mcell(_state(_claim_state(a, r.claims).value))])
    story.append(_table(rows, [55, 60, 95, 220, 73]))


def _cite_state(a: Assessment, cite: str) -> str:
    for ns in a.nodes.values():
        for cs in ns.citations:
            if str(cs.citation) == cite:
                return cs.state.value
    return "missing"


def _currency(story: list[Flowable], a: Assessment, meta: Meta, annex: Annex) -> None:
    _h1(story, "9 Evidence currency")
    _p(story, "The standing of every record when this document was built: hashes recomputed, "
              "artefacts and the files each record is about looked up.")
    rows: list[list[Any]] = [["record", "kind", "state", "reason"]]
    for rid, st in sorted(a.evidence.items()):
        rec = a.records.get(rid)
        spec = a.case.catalogue.get(rid)
        kind = rec.kind.value if rec else (spec.kind.value if spec else "")
        reason = annex.clip(st.reason(), f"record {rid}")
        regen = meta.regenerate.get(rid, "")
        if st.state in (ev.State.MISSING, ev.State.STALE) and regen:
            reason += "<br/>regenerate with: " + annex.clip(regen, f"record {rid}")
        rows.append([_cell(rid), kind, _mcell(_state(st.state.value)), _mcell(reason)])
    story.append(_table(rows, [120, 78, 66, 239]))


def _figures(story: list[Flowable], figs: Sequence[FigureRef]) -> None:
    _h1(story, "10 Figures")
    if not figs:
        _p(story, "No evidence record present lists a figure (PNG artefact).")
        return
    n = 0
    for f in figs:
        try:
            iw, ih = ImageReader(str(f.path)).getSize()
        except (OSError, ValueError):
            continue
        n += 1
        w = min(495.0, float(iw))
        h = ih * w / iw
        if h > 380.0:
            w, h = w * 380.0 / h, 380.0
        note = "" if f.current else " [STALE: the image changed since the record was made]"
        cap = f"Figure {n} ({f.evidence}, {f.rel}): {f.caption}{note}"
        story.append(KeepTogether([Image(str(f.path), width=w, height=h),
                                   Paragraph(para(cap), S["caption"]), Spacer(1, 6)]))


def _residual(story: list[Flowable], a: Assessment, annex: Annex) -> None:
    c = a.case
    _h1(story, "11 Residual risks and undeveloped items")
    if c.risks:
        _h2(story, "Residual risks")
        rows: list[list[Any]] = [["id", "risk", "bears on (state now)"]]
        for k in c.risks:
            bears = "<br/>".join(f"{para(x)} {_state(a.nodes[x].state.value)}" if x in a.nodes
                                 else para(x) for x in k.elements)
            rows.append([k.id, k.text, _mcell(bears)])
        story.append(_table(rows, [35, 338, 130]))
    und = [e for e in c.order() if c.elements[e].undeveloped]
    _h2(story, "Undeveloped elements")
    if und:
        rows = [["id", "statement"]]
        rows += [[e, c.elements[e].text] for e in und]
        story.append(_table(rows, [50, 453]))
    else:
        _p(story, "None.")
    assumptions = [e for e in c.elements.values() if e.type is ElementType.ASSUMPTION]
    if assumptions:
        _h2(story, "Assumptions (unsubstantiated)")
        story.append(_table([["id", "assumption"], *[[e.id, e.text] for e in assumptions]], [50, 453]))
    _h2(story, "Claims not supported by the current evidence")
    bad = [ns for ns in a.unsupported()]
    if not bad:
        _p(story, "None: every goal, strategy and solution is supported.")
        return
    rows = [["id", "state", "reason"]]
    rows += [[ns.id, _mcell(_state(ns.state.value)), _mcell(_node_reason(a, ns, annex))] for ns in bad]
    story.append(_table(rows, [50, 73, 380]))


def _annex(story: list[Flowable], annex: Annex) -> None:
    if not annex.notes:
        return
    _h1(story, "12 Annex: full texts")
    _p(story, f"Evidence text longer than {annex.limit} characters is cut in the tables above; "
              "here it is in full.")
    for n, (where, text) in enumerate(annex.notes, 1):
        story.append(Paragraph(f"<b>A{n}</b> ({para(where)})", S["h2"]))
        # one paragraph per '; '-separated part, so that no single paragraph is taller than a page
        for part in _parts(text):
            story.append(Paragraph(para(part), S["body"]))


def _parts(text: str, size: int = 2000) -> list[str]:
    """``text`` in pieces of at most about ``size`` characters, cut after a '; ' where there is one."""
    out: list[str] = []
    while len(text) > size:
        cut = text.rfind("; ", 0, size)
        cut = cut + 2 if cut > 0 else size
        out.append(text[:cut])
        text = text[cut:]
    return [*out, text] if text else out


def _argv(argv: Sequence[str], keep: int = 10) -> str:
    """A command line for the page: a long one (say 120 trace files) is cut after ``keep``
    arguments, saying how many more the record holds."""
    if len(argv) <= keep + 2:
        return shlex.join(argv)
    return f"{shlex.join(argv[:keep])} ... ({len(argv) - keep} more arguments, all in the record)"


def render(a: Assessment, meta: Meta, figs: Sequence[FigureRef]) -> tuple[bytes, int]:
    """The PDF bytes and its page count."""
    buf = io.BytesIO()
    doc = _Doc(buf, a.case.title, f"safety case digest {meta.digest}")
    story: list[Flowable] = [_Attach(MANIFEST_NAME, meta.manifest,
                                     "cageverify evidence manifest: records, SHA-256s, states")]
    annex = Annex()
    story += _summary(a, meta)
    _identification(story, a, meta, annex)
    _domain(story, a)
    _hazards(story, a)
    _requirements(story, a)
    _diagrams(story, a)
    _argument_table(story, a, annex)
    _evidence(story, a, meta, annex)
    _traceability(story, a)
    _currency(story, a, meta, annex)
    _figures(story, figs)
    _residual(story, a, annex)
    _annex(story, annex)
    doc.build(story)
    return buf.getvalue(), doc.page
