"""The safety-case PDF's building blocks: page templates, paragraph styles, tables, cells
and state markup, headings, the annex of long texts, the embedded-file attachment."""

from __future__ import annotations

import io
from collections.abc import Sequence
from typing import Any

from reportlab.lib import colors
from reportlab.lib.pagesizes import A4, landscape
from reportlab.lib.styles import ParagraphStyle, getSampleStyleSheet
from reportlab.pdfbase.pdfdoc import PDFArray, PDFDictionary, PDFName, PDFStream, PDFString
from reportlab.platypus import (
    BaseDocTemplate,
    CondPageBreak,
    Flowable,
    Frame,
    PageTemplate,
    Paragraph,
    Table,
    TableStyle,
)

from cageverify import __version__
from cageverify.report import diagrams as dg
from cageverify.report.gsn import NodeState
from cageverify.report.text import latin, para

MARGIN = 46.0  # [pt]
MANIFEST_NAME = "evidence-manifest.json"
#: evidence text longer than this is cut in a table cell, in full in the annex
CELL_CHARS = 300

_STATE_COLOUR = {s.value: dg.STROKE[s].hexval()[2:] for s in NodeState}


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


def state_markup(state: str, label: str | None = None) -> str:
    """A state as coloured bold markup (``label`` instead of the state's name)."""
    text = para(label if label is not None else state.upper())
    return f'<font color="#{_STATE_COLOUR.get(state, "000000")}"><b>{text}</b></font>'


def text_cell(text: str, style: str = "cell") -> Paragraph:
    return Paragraph(para(text), S[style])


def markup_cell(markup: str) -> Paragraph:
    return Paragraph(markup, S["cell"])


def grid_table(rows: Sequence[Sequence[Any]], widths: Sequence[float], header: bool = True) -> Table:
    data = [[c if isinstance(c, Flowable) else text_cell(str(c)) for c in r] for r in rows]
    t = Table(data, colWidths=list(widths), repeatRows=1 if header else 0, hAlign="LEFT")
    style: list[Any] = [("GRID", (0, 0), (-1, -1), 0.3, colors.HexColor("#999999")),
             ("VALIGN", (0, 0), (-1, -1), "TOP"),
             ("LEFTPADDING", (0, 0), (-1, -1), 3), ("RIGHTPADDING", (0, 0), (-1, -1), 3),
             ("TOPPADDING", (0, 0), (-1, -1), 1.5), ("BOTTOMPADDING", (0, 0), (-1, -1), 1.5)]
    if header:
        style.append(("BACKGROUND", (0, 0), (-1, 0), colors.HexColor("#e8e8f0")))
    t.setStyle(TableStyle(style))
    return t


class Attachment(Flowable):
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


class CaseDocument(BaseDocTemplate):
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


def heading1(story: list[Flowable], text: str) -> None:
    story.append(CondPageBreak(80))
    story.append(Paragraph(para(text), S["h1"]))


def heading2(story: list[Flowable], text: str) -> None:
    story.append(CondPageBreak(110))
    story.append(Paragraph(para(text), S["h2"]))


def body_text(story: list[Flowable], markup: str) -> None:
    story.append(Paragraph(markup, S["body"]))


def key_value_table(rows: Sequence[tuple[str, Any]]) -> Table:
    return grid_table([[k, v] for k, v in rows], [95, 408], header=False)


__all__ = [
    "CELL_CHARS",
    "MANIFEST_NAME",
    "MARGIN",
    "Annex",
    "Attachment",
    "CaseDocument",
    "S",
    "body_text",
    "grid_table",
    "heading1",
    "heading2",
    "key_value_table",
    "markup_cell",
    "state_markup",
    "text_cell",
]
