"""The prover on deliberately broken specs (tests/specs/broken/), each one flaw
away from the continuous clean spec (tests/specs/clean.toml).

For each spec the set of refuted obligations must be exactly the expected one,
everything else PROVED (never UNKNOWN or ERROR), and every counterexample must
violate its property when checked by hand in exact rationals, with the
reference semantics of conftest.py rather than cageverify's code."""

from __future__ import annotations

import re
from fractions import Fraction
from pathlib import Path

import pytest

from cageverify import prover
from cageverify import spec as specmod
from cageverify.prover import ProofReport, ProofVerdict
from cageverify.prover.engine import Counterexample
from cageverify.prover.obligations import cage_range, catalogue
from cageverify.spec import CageSpec, Metric
from tests.conftest import (
    BROKEN_DIR,
    BUNDLED_SPEC,
    CLEAN_SPEC,
    SPECS_DIR,
    frac,
    metric_value,
    ref_brake,
    ref_cage_brakes,
    ref_demand,
    ref_right_limit,
)

F = Fraction

#: spec file (relative to tests/specs) -> the obligations that must be refuted
EXPECTED: dict[str, set[str]] = {
    "clean.toml": set(),
    "broken/range_above_one.toml": {"TH.range", "TH.full_brake_at_contact"},
    "broken/range_negative.toml": {"TH.range"},
    "broken/rising_slope.toml": {"TTC.monotone", "semantics.risk_monotone"},
    "broken/rising_out_of_range.toml": {"TH.range", "TH.monotone", "semantics.risk_monotone"},
    "broken/jump.toml": {"TTC.continuity"},
    "broken/jump_up.toml": {"TH.continuity", "TH.monotone", "semantics.risk_monotone"},
    "broken/contact_below_one.toml": {"TH.full_brake_at_contact"},
    "broken/ttc_brakes_when_opening.toml": {"semantics.ttc_opening_gap"},
    "broken/ttc_above_jump.toml": {"semantics.ttc_opening_gap", "TTC.continuity", "TTC.monotone",
                                   "semantics.risk_monotone"},
}

_REPORTS: dict[str, tuple[CageSpec, ProofReport]] = {}


def proved(rel: str) -> tuple[CageSpec, ProofReport]:
    """Load and prove a spec once per test session."""
    if rel not in _REPORTS:
        path = BUNDLED_SPEC if rel == "bundled" else SPECS_DIR / rel
        spec = specmod.load(path)
        _REPORTS[rel] = (spec, prover.prove(spec))
    return _REPORTS[rel]


# ------------------------------------------------------------ checking by hand


def violates(spec: CageSpec, oid: str, cex: Counterexample) -> str | None:
    """None if ``cex`` violates obligation ``oid`` of ``spec`` by the reference
    semantics (and any derived values reported in it are right); else why not."""
    scope, _, prop = oid.partition(".")
    if scope in {c.name for c in spec.cages}:
        cage = spec.cage(scope)
        if prop == "range":
            m = metric_value(cex[f"{scope}.metric"])
            if m is not None and m < 0:
                return "metric outside the domain [0, inf]"
            b = ref_brake(cage, m)
            if cex.get("brake") != b:
                return f"reported brake {cex.get('brake')} != {b}"
            return None if not (0 <= b <= 1) else f"brake {b} is in [0, 1]"
        if prop == "monotone":
            lo, hi = metric_value(cex[f"{scope}.metric@lo"]), metric_value(cex[f"{scope}.metric@hi"])
            if any(m is not None and m < 0 for m in (lo, hi)):
                return "metric outside the domain"
            if (lo is None and hi is not None) or (lo is not None and hi is not None and lo > hi):
                return "not lo <= hi"
            b_lo, b_hi = ref_brake(cage, lo), ref_brake(cage, hi)
            if (cex.get("brake@lo"), cex.get("brake@hi")) != (b_lo, b_hi):
                return "reported brakes are wrong"
            return None if b_lo < b_hi else f"brake does not rise: {b_lo} >= {b_hi}"
        if prop == "continuity":
            p = frac(cex[f"{scope}.metric"])
            left, right = ref_brake(cage, p), ref_right_limit(cage, p)
            if p < 0:
                return "point outside the domain"
            if (cex.get("left"), cex.get("right")) != (left, right):
                return f"reported one-sided values {cex.get('left')}, {cex.get('right')} != {left}, {right}"
            return None if left != right else "no jump"
        if prop == "full_brake_at_contact":
            g, v, w = (frac(cex[k]) for k in ("gap_m", "v_host_mps", "v_lead_mps"))
            if g > 0:
                return "not a contact state"
            b = ref_cage_brakes(spec, g, v, w)[scope]
            if cex.get("brake") != b:
                return "reported brake is wrong"
            return None if b != 1 else "full braking at contact"
    if oid == "semantics.ttc_opening_gap":
        g, v, w = (frac(cex[k]) for k in ("gap_m", "v_host_mps", "v_lead_mps"))
        if not (g > 0 and v - w <= 0):
            return "not an opening/constant gap"
        brakes = ref_cage_brakes(spec, g, v, w)
        ttc = [c.name for c in spec.cages if c.metric is Metric.TIME_TO_COLLISION]
        return None if any(brakes[n] > 0 for n in ttc) else "no TTC cage brakes"
    if oid == "semantics.risk_monotone":
        g1, v1, w, g2, v2 = (frac(cex[k]) for k in
                             ("gap_m@1", "v_host_mps@1", "v_lead_mps", "gap_m@2", "v_host_mps@2"))
        if not (g1 <= g2 and v1 >= v2):
            return "state 1 is not riskier than state 2"
        d1, d2 = ref_demand(spec, g1, v1, w), ref_demand(spec, g2, v2, w)
        if (cex.get("demand@1"), cex.get("demand@2")) != (d1, d2):
            return "reported demands are wrong"
        return None if d1 < d2 else f"demand does not fall: {d1} >= {d2}"
    return f"no hand check for {oid}"


# ------------------------------------------------------------ the tests


def test_every_broken_spec_has_expectations() -> None:
    """A spec added to broken/ without an entry in EXPECTED fails here."""
    on_disk = {f"broken/{p.name}" for p in BROKEN_DIR.glob("*.toml")}
    assert on_disk == {k for k in EXPECTED if k.startswith("broken/")}
    assert CLEAN_SPEC.is_file()


@pytest.mark.parametrize("rel", sorted(EXPECTED))
def test_header_comment_names_the_refuted_obligations(rel: str) -> None:
    """Each spec file opens with a comment saying what is broken and naming every
    obligation that must be refuted (so the file documents its own test)."""
    text = (SPECS_DIR / rel).read_text()
    header = "\n".join(line for line in text.splitlines() if line.startswith("#"))
    assert header, "no header comment"
    if rel.startswith("broken/"):
        assert "BROKEN:" in header
        named = set(re.findall(r"\b(?:TH|TTC|semantics|arbitration)\.[a-z_]+", header))
        assert EXPECTED[rel] <= named, f"header does not name {EXPECTED[rel] - named}"
    else:
        assert "PROVED" in header


@pytest.mark.parametrize("rel", sorted(EXPECTED))
def test_refuted_set_is_exact(rel: str) -> None:
    """Exactly the expected obligations are refuted; every other one is proved."""
    spec, report = proved(rel)
    ids = [r.id for r in report.results]
    assert ids == [q.id for q in catalogue(spec)]
    verdicts = {r.id: r.verdict for r in report.results}
    refuted = {i for i, v in verdicts.items() if v is ProofVerdict.REFUTED}
    assert refuted == EXPECTED[rel]
    others = {i: v for i, v in verdicts.items() if i not in EXPECTED[rel]}
    assert all(v is ProofVerdict.PROVED for v in others.values()), others
    assert report.exit_code == (1 if EXPECTED[rel] else 0)


@pytest.mark.parametrize(("rel", "oid"), sorted((k, o) for k, v in EXPECTED.items() for o in v))
def test_counterexample_violates_the_property(rel: str, oid: str) -> None:
    """The counterexample of each refutation really breaks the property, by hand."""
    spec, report = proved(rel)
    r = report.result(oid)
    assert r.verdict is ProofVerdict.REFUTED
    assert r.counterexample is not None
    assert r.reason is None
    why = violates(spec, oid, r.counterexample)
    assert why is None, f"{oid}: {why} ({r.counterexample})"


def test_hand_check_rejects_non_violations(clean: CageSpec) -> None:
    """The hand check can say no: states that satisfy the property are not
    accepted as counterexamples."""
    assert violates(clean, "TH.range", {"TH.metric": F(1), "brake": F(1, 2)}) is not None
    assert violates(clean, "TH.continuity", {"TH.metric": F(8, 5), "left": F(0), "right": F(0)}) is not None
    assert violates(clean, "TTC.monotone", {"TTC.metric@lo": F(1), "TTC.metric@hi": F(2),
                                            "brake@lo": F(1), "brake@hi": F(1, 4)}) is not None
    assert violates(clean, "TH.full_brake_at_contact",
                    {"gap_m": F(0), "v_host_mps": F(1), "v_lead_mps": F(0), "brake": F(1)}) is not None
    assert violates(clean, "semantics.ttc_opening_gap",
                    {"gap_m": F(5), "v_host_mps": F(1), "v_lead_mps": F(2)}) is not None
    assert violates(clean, "semantics.risk_monotone",
                    {"gap_m@1": F(10), "v_host_mps@1": F(20), "v_lead_mps": F(20), "gap_m@2": F(40),
                     "v_host_mps@2": F(20), "demand@1": F(1), "demand@2": F(0)}) is not None


def test_bundled_refutes_only_th_continuity() -> None:
    """The paper's cages: everything holds except the TH cage's jump at 1.6,
    from 0.2 (eq. (11) at TH = 1.6) to 0 just above it."""
    spec, report = proved("bundled")
    refuted = {r.id for r in report.results if r.verdict is ProofVerdict.REFUTED}
    assert refuted == {"TH.continuity"}
    assert all(r.verdict is ProofVerdict.PROVED for r in report.results if r.id != "TH.continuity")
    cex = report.result("TH.continuity").counterexample
    assert cex == {"TH.metric": F(8, 5), "left": F(1, 5), "right": F(0)}
    assert violates(spec, "TH.continuity", cex) is None
    assert report.exit_code == 1
    assert report.counts() == {"proved": 14, "refuted": 1, "unknown": 0, "error": 0}


def test_catalogue_of_a_th_only_spec(tmp_path: Path) -> None:
    """Without a TTC cage there is no semantics.ttc_opening_gap obligation; per
    cage there are four, then five for the arbitration and risk monotonicity."""
    text = (CLEAN_SPEC.read_text().split("[[cage]]")[0] + "[[cage]]"
            + CLEAN_SPEC.read_text().split("[[cage]]")[1])
    spec = specmod.loads(text)
    assert [c.name for c in spec.cages] == ["TH"]
    ids = [q.id for q in catalogue(spec)]
    assert ids == ["TH.range", "TH.monotone", "TH.continuity", "TH.full_brake_at_contact",
                   "arbitration.dominance", "arbitration.minimality", "arbitration.transparency",
                   "arbitration.exclusive_pedals", "arbitration.fail_safe", "semantics.risk_monotone"]
    report = prover.prove(spec)
    assert all(r.verdict is ProofVerdict.PROVED for r in report.results)


def test_only_filter() -> None:
    """prove(only=...) decides just the selected obligations."""
    spec = specmod.load(CLEAN_SPEC)
    report = prover.prove(spec, only=lambda oid: oid.startswith("arbitration."))
    assert [r.id for r in report.results] == [
        "arbitration.dominance", "arbitration.minimality", "arbitration.transparency",
        "arbitration.exclusive_pedals", "arbitration.fail_safe"]


# ------------------------------------------------------------ found bugs


def test_steep_segment_violation_replays() -> None:
    """A steep but well-formed cage: brake 1 up to TH = 1, then down to -1 at
    TH = 1 + 1e-12 (slope -2e12), and -1 beyond. At TH = 1 + 1e-12 the brake is
    -1, outside [0, 1], and the numpy runtime agrees it is out of range (it
    computes -1.000244..., float64 cannot do better at that slope), so the
    range obligation's replay must confirm this counterexample.

    BUG: obligations.cage_range's replay (likewise cage_monotone and
    semantics_risk_monotone) demands |numpy - exact| <= 1e-12 regardless of
    the slope, unlike cage_continuity's slope-scaled slack; the real violation
    is rejected and `cageverify prove` reports it as an internal ERROR (exit 3)
    whenever z3's model lands on the steep segment.
    """
    spec = specmod.loads('''
name = "steep"
[[cage]]
name = "TH"
metric = "time_headway"
above = -1
segments = [
  { upto = 1, slope = 0, intercept = 1 },
  { upto = "1000000000001/1000000000000", slope = -2000000000000, intercept = 2000000000001 },
]
''')
    cage = spec.cage("TH")
    m = F(1000000000001, 10**12)
    assert ref_brake(cage, m) == -1  # by hand: -2e12 * (1 + 1e-12) + 2e12 + 1
    cex: Counterexample = {"TH.metric": m}
    assert cage_range(cage).replay(cex) is None
    assert cex["brake"] == -1
