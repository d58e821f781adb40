"""The safety-case PDF: content, figures, embedded manifest, determinism, staleness, re-checks."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pytest
from PIL import Image, ImageDraw

from cageverify import evidence as ev
from cageverify.errors import InputError
from cageverify.report import builder, gsn
from cageverify.report.gsn import NodeState
from cageverify.report.render import MANIFEST_NAME

pypdf = pytest.importorskip("pypdf")
pdfium = pytest.importorskip("pypdfium2")

REPO = Path(__file__).resolve().parent.parent
REAL_CASE = REPO / "reports" / "safety_case.toml"
CEX = "TH.metric=8/5, left=1/5, right=0"
CODE = ev.CodeVersion("a" * 40, False, "2024-12-16T16:24:00+00:00")

CASE = """
schema = 1
title = "Sample safety case"
system = "a cage around a policy"

[[domain]]
quantity = "host speed"
range = "0 to 40"
unit = "m/s"

[[hazard]]
id = "H1"
text = "rear-end collision"

[[requirement]]
id = "SR1"
text = "the cage brakes fully at contact"
hazards = ["H1"]
claims = ["G1", "G2"]

[[risk]]
id = "R1"
text = "the simulator may be wrong"
elements = ["G4"]

[[evidence]]
id = "EV-prove-sample"
kind = "prove"
text = "the proofs"
produce = "cageverify prove spec.toml --evidence evidence"

[[evidence]]
id = "EV-audit-sample"
kind = "audit"
text = "the audits"

[[evidence]]
id = "EV-ncap-sample"
kind = "evaluate.ncap"
text = "Euro NCAP, not run yet"
produce = "cageverify evaluate ncap idm --evidence evidence"

[[goal]]
id = "G0"
text = "the caged controller avoids rear-end collisions"
supported_by = ["S0"]
in_context_of = ["C-ODD"]

[[strategy]]
id = "S0"
text = "argue over the rules, the loop and the tests"
supported_by = ["G1", "G2", "G3", "G4", "G5"]
in_context_of = ["A-SIM", "J-MAX"]

[[goal]]
id = "G1"
text = "the demand lies in [0, 1]"
supported_by = ["Sn1"]

[[goal]]
id = "G2"
text = "the TH cage is continuous"
supported_by = ["Sn2"]

[[goal]]
id = "G3"
text = "audits find no violation"
supported_by = ["Sn3"]

[[goal]]
id = "G4"
text = "the simulator is validated"
undeveloped = true

[[goal]]
id = "G5"
text = "Euro NCAP cases pass"
supported_by = ["Sn5"]

[[solution]]
id = "Sn1"
text = "range proof"
evidence = ["EV-prove-sample#TH.range"]

[[solution]]
id = "Sn2"
text = "continuity proof"
evidence = ["EV-prove-sample#TH.continuity"]

[[solution]]
id = "Sn3"
text = "trace audit"
evidence = ["EV-audit-sample"]

[[solution]]
id = "Sn5"
text = "NCAP campaign"
evidence = ["EV-ncap-sample"]

[[context]]
id = "C-ODD"
text = "highway following, 0 to 40 m/s"

[[assumption]]
id = "A-SIM"
text = "the simulator is faithful"

[[justification]]
id = "J-MAX"
text = "the arbiter takes the maximum"
"""

ELEMENT_IDS = ["G0", "S0", "G1", "G2", "G3", "G4", "G5", "Sn1", "Sn2", "Sn3", "Sn5", "C-ODD", "A-SIM",
               "J-MAX"]
EVIDENCE_IDS = ["EV-prove-sample", "EV-audit-sample", "EV-ncap-sample"]


def _png(path: Path) -> None:
    img = Image.new("RGB", (240, 120), "white")
    ImageDraw.Draw(img).line([(10, 10), (120, 60), (230, 110)], fill=(200, 0, 0), width=4)
    img.save(path, format="PNG")


def make_sample(root: Path) -> tuple[Path, Path]:
    """A case, a spec, artefacts and two records (the NCAP record is left missing)."""
    root.mkdir(parents=True, exist_ok=True)
    case = root / "case.toml"
    case.write_text(CASE, encoding="utf-8")
    (root / "spec.toml").write_text('name = "sample"\n', encoding="utf-8")
    (root / "ledger.json").write_text('{"results": []}\n', encoding="utf-8")
    _png(root / "curves.png")
    evd = root / "evidence"
    common: dict[str, Any] = {"root": root, "about": {"spec": "spec.toml"}, "code": CODE, "packages": ("numpy",)}
    ev.write_to(evd, ev.make(
        id="EV-prove-sample", kind="prove", command=["cageverify", "prove", "spec.toml"], verdict="fail",
        title="z3 verdicts of the sample spec", figures={"proved": 1, "refuted": 1, "seconds": 0.5},
        checks=[ev.Check("TH.range", ev.Verdict.PASS), ev.Check("TH.continuity", ev.Verdict.FAIL, CEX)],
        tables=[ev.Table("Obligations", ("id", "verdict"), (("TH.range", "proved"),
                                                            ("TH.continuity", "refuted")))],
        artefacts=["ledger.json", "curves.png"], captions={"curves.png": "brake demanded by the TH cage"},
        **common))
    ev.write_to(evd, ev.make(
        id="EV-audit-sample", kind="audit", command=["cageverify", "audit", "t.parquet"], verdict="pass",
        figures={"violations": 0, "collisions": 0}, **common))
    return case, evd


def pdf_text(path: Path) -> str:
    return "\n".join(p.extract_text() or "" for p in pypdf.PdfReader(str(path)).pages)


@pytest.fixture(scope="module")
def sample(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, builder.BuildResult, str]:
    root = tmp_path_factory.mktemp("sample")
    case, evd = make_sample(root)
    res = builder.build(case, evd, root / "out" / "case.pdf", root)
    return root, res, pdf_text(res.path)


# ------------------------------------------------------------------ content


def test_the_text_holds_every_claim_id_and_every_evidence_id(sample: tuple[Path, builder.BuildResult, str]) -> None:
    _, _, text = sample
    for eid in ELEMENT_IDS + EVIDENCE_IDS + ["H1", "SR1", "R1"]:
        assert eid in text, eid


def test_a_failing_proof_is_unsupported_and_shows_its_counterexample(
        sample: tuple[Path, builder.BuildResult, str]) -> None:
    _, res, text = sample
    assert res.statuses["Sn2"].state is NodeState.FAILED
    assert res.statuses["G2"].state is NodeState.FAILED
    assert res.statuses["Sn1"].state is NodeState.SUPPORTED  # same record, passing check
    assert not res.root_supported
    assert CEX in text
    assert "NOT SUPPORTED" in text
    assert res.failures == (f"Sn2 failed: EV-prove-sample#TH.continuity failed: verdict fail: {CEX}",)


def test_a_missing_record_shows_as_missing_with_how_to_produce_it(
        sample: tuple[Path, builder.BuildResult, str]) -> None:
    _, res, text = sample
    assert res.evidence["EV-ncap-sample"].state is ev.State.MISSING
    assert res.statuses["G5"].state is NodeState.MISSING
    assert "cageverify evaluate ncap idm --evidence evidence" in text


def test_provenance_hashes_and_versions_are_in_the_text(sample: tuple[Path, builder.BuildResult, str]) -> None:
    root, res, text = sample
    flat = text.replace("\n", "")
    for p in ("spec.toml", "ledger.json", "curves.png"):
        assert hashlib.sha256((root / p).read_bytes()).hexdigest() in flat, p
    assert res.digest in flat
    assert "cageverify prove spec.toml" in text
    assert "a" * 40 in flat  # the recorded commit


def test_figures_and_tables_of_the_evidence_are_included(sample: tuple[Path, builder.BuildResult, str]) -> None:
    _, res, text = sample
    assert res.figures == 1
    assert "brake demanded by the TH cage" in text
    assert "Obligations" in text
    images = sum(len(p.images) for p in pypdf.PdfReader(str(res.path)).pages)
    assert images == 1


def test_every_page_renders_to_a_non_blank_image(sample: tuple[Path, builder.BuildResult, str]) -> None:
    _, res, _ = sample
    doc = pdfium.PdfDocument(str(res.path))
    try:
        assert len(doc) == res.pages >= 3  # body, landscape diagrams, body
        for i in range(len(doc)):
            arr = doc[i].render(scale=0.6).to_numpy()
            assert (arr[..., :3] < 200).any(axis=-1).mean() > 0.002, f"page {i + 1} is blank"
    finally:
        doc.close()


def test_the_manifest_of_the_evidence_is_embedded(sample: tuple[Path, builder.BuildResult, str]) -> None:
    root, res, _ = sample
    att = pypdf.PdfReader(str(res.path)).attachments
    assert list(att) == [MANIFEST_NAME]
    man = json.loads(att[MANIFEST_NAME][0])
    assert man["digest"] == res.digest
    states = {e["id"]: (e["state"], e["record_sha256"]) for e in man["evidence"]}
    rec_sha = hashlib.sha256((root / "evidence" / "EV-audit-sample.json").read_bytes()).hexdigest()
    assert states["EV-audit-sample"] == ("supported", rec_sha)
    assert states["EV-prove-sample"][0] == "failed"
    assert states["EV-ncap-sample"] == ("missing", None)
    assert man["elements"]["Sn2"] == "failed"


def test_metadata_is_fixed(sample: tuple[Path, builder.BuildResult, str]) -> None:
    _, res, _ = sample
    meta = pypdf.PdfReader(str(res.path)).metadata
    assert meta.title == "Sample safety case"
    assert res.digest in meta.subject
    assert meta.author == "cageverify"
    # ReportLab's invariant mode: a fixed date, not the time of the build
    assert meta["/CreationDate"] == meta["/ModDate"] == "D:20000101000000+00'00'"


# ------------------------------------------------------------------ determinism


def test_two_builds_are_byte_identical(tmp_path: Path) -> None:
    case, evd = make_sample(tmp_path)
    a = builder.build(case, evd, tmp_path / "a.pdf", tmp_path)
    b = builder.build(case, evd, tmp_path / "other" / "b.pdf", tmp_path)
    assert a.path.read_bytes() == b.path.read_bytes()
    assert a.digest == b.digest


def test_the_digest_covers_the_case_and_every_record(tmp_path: Path) -> None:
    case_path, evd = make_sample(tmp_path)
    case = gsn.load(case_path)
    d0 = builder.digest(case, evd)
    assert builder.digest(case, evd) == d0
    rec = ev.load(evd / "EV-audit-sample.json")
    ev.write_to(evd, ev.make(id=rec.id, kind=rec.kind, command=rec.run.command, verdict="fail",
                             root=tmp_path, about={"spec": "spec.toml"}, code=rec.run.code, packages=()))
    d1 = builder.digest(case, evd)
    assert d1 != d0
    case_path.write_text(CASE + "\n# a comment\n", encoding="utf-8")
    assert builder.digest(gsn.load(case_path), evd) != d1


# ------------------------------------------------------------------ currency


def test_editing_the_spec_marks_the_dependent_claims_stale_naming_the_file(tmp_path: Path) -> None:
    case, evd = make_sample(tmp_path)
    before = builder.build(case, evd, tmp_path / "before.pdf", tmp_path)
    assert before.statuses["G1"].state is NodeState.SUPPORTED
    (tmp_path / "spec.toml").write_text('name = "edited"\n', encoding="utf-8")
    after = builder.build(case, evd, tmp_path / "after.pdf", tmp_path)
    for eid in ("Sn1", "G1", "Sn3", "G3", "Sn2", "G2"):
        assert after.statuses[eid].state is NodeState.STALE, eid
    assert "spec spec.toml changed" in after.statuses["G1"].reason() or \
        "spec spec.toml changed" in after.statuses["Sn1"].reason()
    text = pdf_text(after.path)
    assert "STALE" in text
    assert "spec spec.toml changed" in text
    assert any(f.startswith("Sn1 stale") for f in after.failures)


def test_a_deleted_artefact_makes_its_claims_missing(tmp_path: Path) -> None:
    case, evd = make_sample(tmp_path)
    (tmp_path / "ledger.json").unlink()
    res = builder.check(case, evd, tmp_path)
    assert res.statuses["Sn1"].state is NodeState.MISSING
    assert "artefact ledger.json is absent" in res.statuses["Sn1"].reason()


def test_check_strict_lists_every_unsupported_claim(tmp_path: Path) -> None:
    case, evd = make_sample(tmp_path)
    lax = builder.check(case, evd, tmp_path)
    strict = builder.check(case, evd, tmp_path, strict=True)
    assert [f.split()[0] for f in lax.failures] == ["Sn2"]
    assert [f.split()[0] for f in strict.failures] == ["G0", "S0", "G2", "Sn2", "G4", "G5", "Sn5"]
    assert not strict.ok and not lax.ok


def test_check_passes_when_everything_is_supported(tmp_path: Path) -> None:
    case, evd = make_sample(tmp_path)
    text = CASE.replace('supported_by = ["G1", "G2", "G3", "G4", "G5"]', 'supported_by = ["G1", "G3"]')
    for block in ("G2", "G4", "G5", "Sn2", "Sn5"):
        start = text.index(f'id = "{block}"')
        text = text[:text.rindex("[[", 0, start)] + text[text.index("\n\n", start):]
    text = text.replace('claims = ["G1", "G2"]', 'claims = ["G1"]').replace('elements = ["G4"]', "elements = []")
    case.write_text(text, encoding="utf-8")
    res = builder.check(case, evd, tmp_path, strict=True)
    assert res.ok and res.root_supported, res.failures


# ------------------------------------------------------------------ the bundled case


def test_the_bundled_case_builds_with_no_records_and_claims_nothing(tmp_path: Path) -> None:
    res = builder.build(REAL_CASE, tmp_path / "evidence", tmp_path / "case.pdf", REPO)
    assert not res.root_supported
    assert all(st.state is ev.State.MISSING for st in res.evidence.values())
    text = pdf_text(res.path)
    case = gsn.load(REAL_CASE)
    for eid in [*case.elements, *case.catalogue]:
        assert eid in text, eid


def _full_evidence(evd: Path) -> None:
    """Records for every catalogue entry of the bundled case, the prove record from the ledger."""
    case = gsn.load(REAL_CASE)
    ledger = json.loads((REPO / "proofs" / "kuutti2021" / "ledger.json").read_text(encoding="utf-8"))
    verdicts = {"proved": ev.Verdict.PASS, "refuted": ev.Verdict.FAIL}
    checks = [ev.Check(r["id"], verdicts.get(r["verdict"], ev.Verdict.INCONCLUSIVE),
                       ", ".join(f"{k}={v}" for k, v in (r["counterexample"] or {}).items()))
              for r in ledger["results"]]
    for spec in case.catalogue.values():
        kw: dict[str, Any] = {"verdict": "pass", "about": {"spec": "cageverify/specs/kuutti2021.toml"}}
        if spec.kind is ev.Kind.PROVE:
            kw.update(verdict="fail", checks=checks,
                      artefacts=["proofs/kuutti2021/ledger.json", "proofs/kuutti2021/cages.png"],
                      captions={"proofs/kuutti2021/cages.png": "the paper's cages"})
        if spec.kind is ev.Kind.TRAIN:
            kw.update(artefacts=["training/curves_deep.png"],
                      about={"spec": "cageverify/specs/kuutti2021.toml", "config": "training/ddpg_sc.toml"})
        ev.write_to(evd, ev.make(id=spec.id, kind=spec.kind, command=spec.produce.split(), root=REPO,
                                 code=ev.CodeVersion(), packages=(), **kw))


def test_the_bundled_case_with_a_full_evidence_set(tmp_path: Path) -> None:
    evd = tmp_path / "evidence"
    _full_evidence(evd)
    res = builder.build(REAL_CASE, evd, tmp_path / "case.pdf", REPO)
    st = res.statuses
    assert st["G1.1"].state is NodeState.SUPPORTED
    assert st["Sn1.4"].state is NodeState.FAILED  # the TH cage's jump at TH = 1.6 s
    assert "TH.metric=8/5" in st["Sn1.4"].reason()
    assert st["G3.4"].state is NodeState.UNDEVELOPED
    assert st["G0"].state is NodeState.FAILED
    assert res.figures == 2
    text = pdf_text(res.path)
    assert "TH.metric=8/5, left=1/5, right=0" in text
    assert "the paper's cages" in text


# ------------------------------------------------------------------ re-checking


class FakeRunner:
    """Returns a fixed exit code per command and may act on the files, like a real re-run."""

    def __init__(self, codes: dict[str, int], action: Any = None) -> None:
        self.codes, self.action = codes, action
        self.calls: list[tuple[tuple[str, ...], Path]] = []

    def __call__(self, argv: Sequence[str], cwd: Path) -> int:
        self.calls.append((tuple(argv), cwd))
        if self.action is not None:
            self.action(argv)
        return self.codes[argv[1]]


def test_recheck_holds_when_each_command_reproduces_its_verdict(tmp_path: Path) -> None:
    _, evd = make_sample(tmp_path)
    run = FakeRunner({"prove": 1, "audit": 0})
    out = builder.recheck(evd, tmp_path, run=run)
    assert [(o.id, o.holds) for o in out] == [("EV-audit-sample", True), ("EV-prove-sample", True)]
    assert run.calls == [(("cageverify", "audit", "t.parquet"), tmp_path),
                         (("cageverify", "prove", "spec.toml"), tmp_path)]


def test_recheck_reports_a_changed_exit_code(tmp_path: Path) -> None:
    _, evd = make_sample(tmp_path)
    out = builder.recheck(evd, tmp_path, run=FakeRunner({"prove": 1, "audit": 1}))
    bad = {o.id: o for o in out if not o.holds}
    assert list(bad) == ["EV-audit-sample"]
    assert bad["EV-audit-sample"].reasons == ("exit code 1, expected 0 (verdict pass)",)


def test_recheck_reports_artefacts_that_are_not_reproduced(tmp_path: Path) -> None:
    _, evd = make_sample(tmp_path)

    def rewrite(argv: Sequence[str]) -> None:
        if argv[1] == "prove":
            (tmp_path / "ledger.json").write_text('{"results": ["different"]}\n', encoding="utf-8")

    out = {o.id: o for o in builder.recheck(evd, tmp_path, run=FakeRunner({"prove": 1, "audit": 0}, rewrite))}
    assert not out["EV-prove-sample"].holds
    assert out["EV-prove-sample"].reasons[0].startswith("not reproduced: artefact ledger.json changed")
    assert out["EV-audit-sample"].holds


def test_recheck_compares_a_rewritten_record(tmp_path: Path) -> None:
    _, evd = make_sample(tmp_path)

    def rewrite(argv: Sequence[str]) -> None:
        if argv[1] == "prove":
            old = ev.load(evd / "EV-prove-sample.json")
            ev.write_to(evd, ev.Evidence(
                id=old.id, kind=old.kind, verdict=old.verdict, run=old.run, title=old.title,
                figures={**old.figures, "seconds": 0.7},
                checks=(ev.Check("TH.range", ev.Verdict.PASS), ev.Check("TH.continuity", ev.Verdict.PASS)),
                artefacts=old.artefacts, about=old.about, recheck=old.recheck))

    out = {o.id: o for o in builder.recheck(evd, tmp_path, run=FakeRunner({"prove": 1, "audit": 0}, rewrite))}
    prove = out["EV-prove-sample"]
    assert not prove.holds
    assert prove.reasons == ("check TH.continuity: fail -> pass",)
    assert prove.notes == ("figure seconds: 0.5 -> 0.7",)  # figures are noted, not failures


def test_recheck_of_an_unknown_id_is_an_input_error(tmp_path: Path) -> None:
    _, evd = make_sample(tmp_path)
    with pytest.raises(InputError, match="no evidence record EV-nope"):
        builder.recheck(evd, tmp_path, run=FakeRunner({}), ids=["EV-nope"])


def test_building_into_a_copied_tree_gives_the_same_pdf(tmp_path: Path) -> None:
    # nothing absolute or host-specific is written into the document
    case, evd = make_sample(tmp_path / "one")
    a = builder.build(case, evd, tmp_path / "a.pdf", tmp_path / "one")
    shutil.copytree(tmp_path / "one", tmp_path / "two")
    b = builder.build(tmp_path / "two" / "case.toml", tmp_path / "two" / "evidence", tmp_path / "b.pdf",
                      tmp_path / "two")
    assert a.path.read_bytes() == b.path.read_bytes()


# ------------------------------------------------------------------ diagrams


def _shapes(drawing: Any) -> list[Any]:
    out: list[Any] = []
    stack = list(drawing.contents)
    while stack:
        s = stack.pop(0)
        if hasattr(s, "contents"):
            stack[:0] = list(s.contents)
        else:
            out.append(s)
    return out


def test_diagrams_draw_the_gsn_shape_of_each_element(tmp_path: Path) -> None:
    from reportlab.graphics.shapes import Circle, Ellipse, Polygon, Rect, String

    from cageverify.report import diagrams

    case, evd = make_sample(tmp_path)
    c = gsn.load(case)
    a = gsn.assess(c, ev.load_dir(evd), tmp_path)
    (d,) = diagrams.diagrams(c, a, 2000, 2000)
    shapes = _shapes(d.drawing)
    texts = [s.text for s in shapes if isinstance(s, String)]
    assert {"G0  [FAILED]", "Sn1  [SUPPORTED]", "G4  [UNDEVELOPED]", "C-ODD", "A-SIM", "J-MAX"} <= set(texts)
    rects = [s for s in shapes if isinstance(s, Rect)]
    assert sum(1 for r in rects if r.rx == 0) == 6             # the six goals
    assert sum(1 for r in rects if r.rx > 0) == 1              # the context: rounded
    assert sum(1 for s in shapes if isinstance(s, Circle)) == 4  # the four solutions
    assert sum(1 for s in shapes if isinstance(s, Ellipse)) == 2  # assumption and justification
    assert texts.count("A") == 1 and texts.count("J") == 1
    # the strategy's parallelogram: four corners, top edge shifted right of the bottom edge
    quads = [s for s in shapes if isinstance(s, Polygon) and len(s.points) == 8]
    para = [q for q in quads if q.points[1] == q.points[3] and q.points[0] > q.points[6]]
    assert len(para) == 1
    # the undeveloped G4 carries a hollow diamond: a 4-corner polygon with a white fill
    diamonds = [q for q in quads if q not in para and q.points[0] == q.points[4]]
    assert len(diamonds) == 1


def _wide_case(n: int) -> str:
    goals = "".join(f'\n[[goal]]\nid = "G{i}"\ntext = "claim {i} about part {i} of the system"\n'
                    f'supported_by = ["Sn{i}"]\n\n[[solution]]\nid = "Sn{i}"\ntext = "s {i}"\n'
                    f'evidence = ["EV-x"]\n' for i in range(1, n + 1))
    kids = ", ".join(f'"G{i}"' for i in range(1, n + 1))
    return ('schema = 1\ntitle = "wide"\n\n[[evidence]]\nid = "EV-x"\nkind = "audit"\ntext = "x"\n\n'
            f'[[goal]]\nid = "G0"\ntext = "top"\nsupported_by = ["S0", "S1"]\n\n'
            f'[[strategy]]\nid = "S0"\ntext = "left half"\nsupported_by = [{kids}]\n\n'
            '[[strategy]]\nid = "S1"\ntext = "right half, sharing G1"\nsupported_by = ["G1"]\n' + goals)


def test_a_large_argument_is_cut_into_diagrams_that_fit(tmp_path: Path) -> None:
    from cageverify.report import diagrams

    path = tmp_path / "wide.toml"
    path.write_text(_wide_case(14), encoding="utf-8")
    c = gsn.load(path)
    ds = diagrams.diagrams(c, None, 700, 450)
    assert len(ds) >= 2
    for d in ds:
        assert d.drawing.width <= 700 + 1e-6 and d.drawing.height <= 450 + 1e-6
    texts = [s.text for d in ds for s in _shapes(d.drawing) if hasattr(s, "text")]
    assert any(t.startswith("continued in diagram ") for t in texts)
    shown = {i for d in ds for i in d.ids}
    assert shown == set(c.elements)  # every element appears in some diagram


def test_the_pdf_of_a_large_argument_has_every_diagram(tmp_path: Path) -> None:
    path = tmp_path / "wide.toml"
    path.write_text(_wide_case(14), encoding="utf-8")
    res = builder.build(path, tmp_path / "evidence", tmp_path / "wide.pdf", tmp_path)
    text = pdf_text(res.path)
    assert "Diagram 2: the argument from" in text
    for i in range(15):
        assert f"G{i}" in text


# ------------------------------------------------------------------ any state of the evidence, no crash


def _audit_of_many_traces(root: Path, evd: Path, n: int = 150) -> ev.Evidence:
    """EV-audit-sample as the real EV-audit was: the traces themselves as artefacts."""
    (root / "traces").mkdir()
    paths = []
    for i in range(n):
        (root / "traces" / f"seed{1000000 + i}.parquet").write_bytes(bytes([i % 256]) * 64)
        paths.append(f"traces/seed{1000000 + i}.parquet")
    rec = ev.make(id="EV-audit-sample", kind="audit", command=["cageverify", "audit", *paths], verdict="pass",
                  root=root, artefacts=paths, code=CODE, packages=())
    ev.write_to(evd, rec)
    return rec


def test_a_reason_taller_than_a_page_is_cut_in_its_cell_and_given_in_full_in_the_annex(tmp_path: Path) -> None:
    """The fresh-clone crash: 150 absent traces made a reason of about 15,000 characters, one table
    cell taller than a page (ReportLab's LayoutError)."""
    case, evd = make_sample(tmp_path)
    _audit_of_many_traces(tmp_path, evd)
    shutil.rmtree(tmp_path / "traces")
    res = builder.build(case, evd, tmp_path / "case.pdf", tmp_path)
    reason = res.evidence["EV-audit-sample"].reason()
    assert res.evidence["EV-audit-sample"].state is ev.State.MISSING and len(reason) > 10000
    text = pdf_text(res.path)
    flat = " ".join(text.split())
    assert "annex note A1" in flat
    assert "12 Annex: full texts" in text
    # the last trace is only in the annex: every absent trace is named there
    assert flat.count("traces/seed1000149.parquet is absent") == 1
    assert "traces/seed1000000.parquet is absent" in flat


def test_a_corrupt_record_is_named_with_the_command_that_regenerates_it(tmp_path: Path) -> None:
    case, evd = make_sample(tmp_path)
    (evd / "EV-ncap-sample.json").write_text("{ not json", encoding="utf-8")
    ev.write(evd / "EV-stray.json", ev.load(evd / "EV-audit-sample.json"))  # its id is not its name
    res = builder.build(case, evd, tmp_path / "case.pdf", tmp_path)
    st = res.evidence["EV-ncap-sample"]
    assert st.state is ev.State.MISSING and st.reason().startswith("corrupt record: ")
    assert "not JSON" in st.reason()
    assert res.evidence["EV-stray"].state is ev.State.MISSING
    assert res.failures[0] == (f"EV-ncap-sample corrupt: {res.corrupt['EV-ncap-sample']}; regenerate with: "
                               "cageverify evaluate ncap idm --evidence evidence")
    assert any(f.startswith("EV-stray corrupt: ") and "does not match its file name" in f for f in res.failures)
    assert not res.ok
    text = " ".join(pdf_text(res.path).split())
    assert "corrupt record" in text and "cageverify evaluate ncap idm --evidence evidence" in text


def test_a_record_of_the_wrong_kind_counts_as_corrupt(tmp_path: Path) -> None:
    case, evd = make_sample(tmp_path)
    rec = ev.load(evd / "EV-audit-sample.json")
    ev.write_to(evd, dataclasses.replace(rec, kind=ev.Kind.PROVE))
    res = builder.check(case, evd, tmp_path)
    assert res.evidence["EV-audit-sample"].state is ev.State.MISSING
    assert "expects audit" in res.evidence["EV-audit-sample"].reason()


def test_a_layout_failure_is_a_report_error_and_writes_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from reportlab.platypus.doctemplate import LayoutError

    from cageverify.report import render

    case, evd = make_sample(tmp_path)

    def fail(*args: object) -> tuple[bytes, int]:
        raise LayoutError("Flowable <Table> too large on page 11\nin frame 'f'")

    monkeypatch.setattr(render, "render", fail)
    with pytest.raises(builder.ReportError) as e:
        builder.build(case, evd, tmp_path / "case.pdf", tmp_path)
    assert str(e.value) == ("the PDF could not be made: LayoutError: Flowable <Table> too large on page 11 "
                            "in frame 'f'")
    assert not (tmp_path / "case.pdf").exists()


# ------------------------------------------------------------------ provenance: one clean commit, its date


def test_the_issue_date_is_the_date_of_the_one_clean_commit(sample: tuple[Path, builder.BuildResult, str]) -> None:
    _, res, text = sample
    assert res.provenance == builder.Provenance("a" * 40, "2024-12-16T16:24:00+00:00", ())
    assert res.provenance.issue_date == "2024-12-16"
    flat = " ".join(text.split())
    assert f"Issue date: 2024-12-16 (the date of commit {'a' * 12}, from which all the evidence comes)" in flat
    man = json.loads(pypdf.PdfReader(str(res.path)).attachments[MANIFEST_NAME][0])
    assert man["provenance"] == {"commit": "a" * 40, "commit_date": "2024-12-16T16:24:00+00:00",
                                 "issue_date": "2024-12-16", "problems": []}


def _recode(evd: Path, rid: str, code: ev.CodeVersion) -> None:
    rec = ev.load(evd / f"{rid}.json")
    ev.write_to(evd, dataclasses.replace(rec, run=dataclasses.replace(rec.run, code=code)))


@pytest.mark.parametrize(("code", "problem"), [
    (ev.CodeVersion("b" * 40, False, "2024-12-17T09:00:00+00:00"), "the evidence comes from 2 commits: "
     "aaaaaaaaaaaa (EV-audit-sample); bbbbbbbbbbbb (EV-prove-sample)"),
    (dataclasses.replace(CODE, dirty=True), "run on a dirty tree (tracked files differed from the commit): "
     "EV-prove-sample"),
    (dataclasses.replace(CODE, dirty=None), "whether the tree was clean is not recorded: EV-prove-sample"),
    (ev.CodeVersion(), "not run in a git checkout (commit unknown): EV-prove-sample"),
])
def test_evidence_not_from_one_clean_commit_gives_no_issue_date(tmp_path: Path, code: ev.CodeVersion,
                                                                problem: str) -> None:
    case, evd = make_sample(tmp_path)
    _recode(evd, "EV-prove-sample", code)
    lax = builder.check(case, evd, tmp_path)
    assert lax.provenance.issue_date is None
    assert problem in lax.provenance.problems
    assert not any(f.startswith("provenance") for f in lax.failures)  # only --strict fails on it
    strict = builder.check(case, evd, tmp_path, strict=True)
    assert f"provenance: {problem}" in strict.failures
    res = builder.build(case, evd, tmp_path / "case.pdf", tmp_path)
    assert "Issue date: none" in " ".join(pdf_text(res.path).split())


def test_records_that_do_not_name_their_commit_date_leave_the_case_undated(tmp_path: Path) -> None:
    case, evd = make_sample(tmp_path)
    for rid in ("EV-prove-sample", "EV-audit-sample"):
        _recode(evd, rid, ev.CodeVersion("a" * 40, False))
    prov = builder.check(case, evd, tmp_path).provenance
    assert prov.issue_date is None and prov.commit == "a" * 40
    assert prov.problems == ("the date of the commit is not recorded (records made before cageverify recorded "
                             "it): EV-audit-sample, EV-prove-sample",)


def test_no_record_no_issue_date() -> None:
    assert builder.provenance({}).problems == ("no evidence record: nothing to date the case by",)


# ------------------------------------------------------------------ reproducibility and budgets


def test_strict_fails_on_a_record_a_wall_clock_guard_cut_short(tmp_path: Path) -> None:
    case, evd = make_sample(tmp_path)
    rec = ev.load(evd / "EV-audit-sample.json")
    ev.write_to(evd, dataclasses.replace(rec, reproducible=False, budgets={"z3_rlimit": 1000}))
    lax = builder.check(case, evd, tmp_path)
    assert not any("reproducible" in f for f in lax.failures)
    strict = builder.check(case, evd, tmp_path, strict=True)
    assert "EV-audit-sample not reproducible: a wall-clock guard cut a verdict short" in strict.failures
    res = builder.build(case, evd, tmp_path / "case.pdf", tmp_path)
    flat = " ".join(pdf_text(res.path).split())
    assert "a wall-clock guard cut a verdict short" in flat and '"z3_rlimit": 1000' in flat


def _rewriter(evd: Path, rid: str, **changes: Any) -> Any:
    def rewrite(argv: Sequence[str]) -> None:
        old = ev.load(evd / f"{rid}.json")
        ev.write_to(evd, dataclasses.replace(old, **{k: (v(old) if callable(v) else v) for k, v in changes.items()}))
    return rewrite


@pytest.mark.parametrize(("changes", "reason"), [
    ({"figures": lambda r: {**r.figures, "proved": 2}}, "figure proved: 1 -> 2"),
    ({"figures": lambda r: {**r.figures, "proved": 1.0}}, "figure proved: 1 -> 1.0"),
    ({"budgets": {"z3_rlimit": 5}}, 'budgets {} -> {"z3_rlimit":5}: not the same run'),
    ({"reproducible": False}, "the re-run was cut short by a wall-clock guard (not reproducible)"),
    ({"checks": lambda r: (*r.checks, ev.Check("new", ev.Verdict.PASS))}, "check new is new"),
])
def test_recheck_reproduces_counts_budgets_and_checks_exactly(tmp_path: Path, changes: dict[str, Any],
                                                              reason: str) -> None:
    _, evd = make_sample(tmp_path)
    run = FakeRunner({"prove": 1, "audit": 0}, _rewriter(evd, "EV-prove-sample", **changes))
    out = {o.id: o for o in builder.recheck(evd, tmp_path, run=run, ids=["EV-prove-sample"])}
    assert not out["EV-prove-sample"].holds
    assert out["EV-prove-sample"].reasons == (reason,)


def test_a_record_that_is_not_reproducible_cannot_be_rechecked(tmp_path: Path) -> None:
    _, evd = make_sample(tmp_path)
    rec = ev.load(evd / "EV-prove-sample.json")
    ev.write_to(evd, dataclasses.replace(rec, reproducible=False))
    run = FakeRunner({"prove": 1, "audit": 0})
    (out,) = builder.recheck(evd, tmp_path, run=run, ids=["EV-prove-sample"])
    assert not out.holds and out.returncode is None and "not reproducible" in out.reasons[0]
    assert run.calls == []


def test_recheck_names_a_corrupt_record(tmp_path: Path) -> None:
    _, evd = make_sample(tmp_path)
    (evd / "EV-ncap-sample.json").write_text("[]", encoding="utf-8")
    out = {o.id: o for o in builder.recheck(evd, tmp_path, run=FakeRunner({"prove": 1, "audit": 0}))}
    assert not out["EV-ncap-sample"].holds and out["EV-ncap-sample"].reasons[0].startswith("corrupt record: ")
    assert out["EV-audit-sample"].holds and out["EV-prove-sample"].holds


# ------------------------------------------------------------------ files not kept, and the committed case


def test_a_digest_list_gives_the_same_pdf_with_or_without_the_files_it_names(tmp_path: Path) -> None:
    case, evd = make_sample(tmp_path)
    (tmp_path / "traces").mkdir()
    files = []
    for i in range(3):
        (tmp_path / "traces" / f"t{i}.parquet").write_bytes(bytes([i]) * 50)
        files.append(f"traces/t{i}.parquet")
    ev.write_digests(tmp_path / "audit.json", tmp_path, files)
    ev.write_to(evd, ev.make(id="EV-audit-sample", kind="audit", command=["cageverify", "audit", *files],
                             verdict="pass", root=tmp_path, artefacts=["audit.json"], digest_lists=["audit.json"],
                             code=CODE, packages=()))
    present = builder.build(case, evd, tmp_path / "present.pdf", tmp_path)
    shutil.rmtree(tmp_path / "traces")  # a fresh clone: the traces are not committed
    absent = builder.build(case, evd, tmp_path / "absent.pdf", tmp_path)
    assert present.evidence["EV-audit-sample"].state is absent.evidence["EV-audit-sample"].state \
        is ev.State.SUPPORTED
    assert absent.evidence["EV-audit-sample"].notes
    assert present.path.read_bytes() == absent.path.read_bytes()
    assert "digest list of 3 files not kept in the repository" in " ".join(pdf_text(absent.path).split())
    (tmp_path / "traces").mkdir()
    (tmp_path / "traces" / "t1.parquet").write_bytes(b"regenerated differently")
    stale = builder.build(case, evd, tmp_path / "stale.pdf", tmp_path)
    assert stale.evidence["EV-audit-sample"].state is ev.State.STALE
    assert "traces/t1.parquet (listed in audit.json) changed" in " ".join(pdf_text(stale.path).split())


def test_the_committed_pdf_is_what_a_fresh_clone_builds(tmp_path: Path) -> None:
    """`cageverify report build` on a fresh clone reproduces reports/safety_case.pdf byte for byte,
    and no record the case cites is missing there (rebuild it with `make report` after a change)."""
    from tests.checkout import fresh_copy

    root = fresh_copy(tmp_path / "clone")
    res = builder.build(root / "reports" / "safety_case.toml", root / "reports" / "evidence", tmp_path / "case.pdf",
                        root)
    missing = [f"{rid}: {st.reason()[:200]}" for rid, st in res.evidence.items() if st.state is ev.State.MISSING]
    assert not missing, missing
    assert res.path.read_bytes() == (REPO / "reports" / "safety_case.pdf").read_bytes(), (
        "reports/safety_case.pdf is not what `cageverify report build` makes from the repository: run `make report`")


def test_hostile_evidence_text_never_breaks_the_layout(tmp_path: Path) -> None:
    """Long titles, a word of 20,000 characters, a table cell and a figure of 5,000, control
    characters and symbols outside the PDF fonts: the PDF is made, the texts go to the annex."""
    case, evd = make_sample(tmp_path)
    word = "x" * 20000
    rec = ev.load(evd / "EV-audit-sample.json")
    ev.write_to(evd, dataclasses.replace(
        rec, verdict=ev.Verdict.FAIL, title="a title " * 400,
        checks=tuple(ev.Check(f"check{i}", ev.Verdict.FAIL, word if i == 0 else "\u2264\u221e\x07 " * 900)
                     for i in range(40)),
        figures={"reason": "because " * 700, "n": 3},
        tables=(ev.Table("t", ("a", "b"), (("y" * 5000, 1), ("z", 2.5))),)))
    res = builder.build(case, evd, tmp_path / "case.pdf", tmp_path)
    assert res.pages > 5 and res.evidence["EV-audit-sample"].state is ev.State.FAILED
    text = pdf_text(res.path)
    assert "12 Annex: full texts" in text
