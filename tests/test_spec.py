"""The spec format: exact numbers, optional keys, hashing, bundled names, and the
bundled spec against the paper's equations (PAPER.md, "The safety cages")."""

from __future__ import annotations

import dataclasses
import hashlib
from fractions import Fraction
from pathlib import Path

import pytest

from cageverify import spec as specmod
from cageverify.errors import InputError, SpecError
from cageverify.spec import Cage, CageSpec, Metric, Segment
from tests.conftest import BUNDLED_SPEC, CLEAN_SPEC, cage_toml, segment, spec_toml, write_spec

F = Fraction

# ---------------------------------------------------------------- numbers


@pytest.mark.parametrize(("literal", "expected"), [
    ("0.1", F(1, 10)),            # a TOML float, read as written, not as the binary 0.1000000000000000055...
    ("0.3", F(3, 10)),
    ("-0.5", F(-1, 2)),
    ("+2.5", F(5, 2)),
    ('"-5/6"', F(-5, 6)),         # a string fraction
    ('" 4 / 3 "', F(4, 3)),       # spaces around a fraction are fine
    ('"1/-2"', F(-1, 2)),
    ('"0.25"', F(1, 4)),          # a decimal string
    ('"-.5"', F(-1, 2)),
    ('"1e-3"', F(1, 1000)),
    ("2", F(2)),                  # an integer
    ("-3", F(-3)),
    ("0x10", F(16)),              # TOML hex integer
    ("1e-3", F(1, 1000)),         # exponent float
    ("2.5E2", F(250)),
    ("1_000.5", F(2001, 2)),      # underscores in a TOML float
    ("1_000", F(1000)),           # underscores in a TOML integer
    ("0.1000000000000000055511151231257827", F("0.1000000000000000055511151231257827")),
])
def test_numbers_are_exact(literal: str, expected: Fraction) -> None:
    """Every way of writing a number gives the exact rational written."""
    text = spec_toml([cage_toml(segments=[segment(upto="0.5"), segment(upto="1e9", slope=literal)])])
    cage = specmod.loads(text).cages[0]
    got = cage.segments[1].slope
    assert isinstance(got, Fraction)
    assert got == expected


def test_float_literal_is_not_the_binary_float() -> None:
    """0.1 is 1/10 exactly; Fraction(0.1) (the nearest double) is something else."""
    text = spec_toml([cage_toml(above="0.1")])
    above = specmod.loads(text).cages[0].above
    assert above == F(1, 10)
    assert above != F(0.1)


@pytest.mark.parametrize(("raw", "expected"), [
    (7, F(7)), ("3/4", F(3, 4)), ("  -2.5 ", F(-5, 2)), ("1.", F(1)), (".5", F(1, 2)),
])
def test_parse_number_direct(raw: object, expected: Fraction) -> None:
    """parse_number on the Python values TOML produces."""
    assert specmod.parse_number(raw, "src", "f") == expected


def test_parse_number_rejects_bool_before_int() -> None:
    """A boolean is an int in Python but never a number in a spec."""
    with pytest.raises(SpecError) as info:
        specmod.parse_number(True, "src", "cage[0].above")
    assert info.value.field == "cage[0].above"
    assert "boolean" in info.value.problem


# ---------------------------------------------------------------- structure


def test_description_is_optional() -> None:
    """No description gives the empty string; one given is kept verbatim."""
    assert specmod.loads(spec_toml()).description == ""
    text = spec_toml(extra_top='description = "two cages, eq. (11)-(13)"')
    assert specmod.loads(text).description == "two cages, eq. (11)-(13)"


def test_segments_and_bounds_kept_in_order(bundled: CageSpec) -> None:
    """Segments keep their order and values; bounds are the upto values."""
    text = spec_toml([cage_toml(above="0.25", segments=[
        segment("0.5", "0", "1"), segment('"3/4"', "-2", "2"), segment("2", '"-1/5"', "0.65")])])
    cage = specmod.loads(text).cages[0]
    assert cage.name == "TH"
    assert cage.metric is Metric.TIME_HEADWAY
    assert cage.above == F(1, 4)
    assert cage.bounds == (F(1, 2), F(3, 4), F(2))
    assert cage.segments == (Segment(F(1, 2), F(0), F(1)), Segment(F(3, 4), F(-2), F(2)),
                             Segment(F(2), F(-1, 5), F(13, 20)))


def test_single_segment_and_negative_bounds_are_allowed() -> None:
    """A cage may have one segment, and bounds below zero (unusual but well formed)."""
    text = spec_toml([cage_toml(segments=[segment("-1", "0", "1")])])
    assert specmod.loads(text).cages[0].bounds == (F(-1),)


def test_segment_value_at() -> None:
    """Segment.value_at is slope * metric + intercept, exactly."""
    seg = Segment(F(8, 5), F(-1, 2), F(1))
    assert seg.value_at(F(8, 5)) == F(1, 5)


def test_spec_values_are_frozen(bundled: CageSpec) -> None:
    """Specs are frozen values: nothing can change a cage after it was read."""
    with pytest.raises(dataclasses.FrozenInstanceError):
        bundled.cages[0].above = F(1)  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        bundled.cages[0].segments[0].slope = F(1)  # type: ignore[misc]


def test_cage_lookup_and_metrics(bundled: CageSpec) -> None:
    """CageSpec.cage finds by name; has_metric reports the metrics used."""
    assert bundled.cage("TTC").metric is Metric.TIME_TO_COLLISION
    with pytest.raises(KeyError):
        bundled.cage("nope")
    assert bundled.has_metric(Metric.TIME_HEADWAY)
    th_only = specmod.loads(spec_toml([cage_toml()]))
    assert not th_only.has_metric(Metric.TIME_TO_COLLISION)


def test_metric_spellings() -> None:
    """The two metric names of the format."""
    assert {m.value for m in Metric} == {"time_headway", "time_to_collision"}


def test_comments_and_multiple_cages() -> None:
    """Comments are ignored; cages are kept in file order."""
    text = "# header\n" + spec_toml([cage_toml('"B"'), cage_toml('"A"', '"time_to_collision"')])
    assert [c.name for c in specmod.loads(text).cages] == ["B", "A"]


# ---------------------------------------------------------------- hashing and sources


def test_sha256_is_of_the_file_bytes(tmp_path: Path) -> None:
    """load() hashes the bytes on disk (CRLF and comments included), so
    `sha256sum spec.toml` gives the same digest."""
    raw = spec_toml().replace("\n", "\r\n").encode() + b"# trailing comment\r\n"
    path = write_spec(tmp_path, raw)
    loaded = specmod.load(path)
    assert loaded.sha256 == hashlib.sha256(raw).hexdigest()
    assert loaded.source == str(path)


def test_sha256_changes_with_any_byte(tmp_path: Path) -> None:
    """Two files differing only in a comment have different digests but equal cages."""
    a = specmod.load(write_spec(tmp_path, spec_toml() + "# a\n", "a.toml"))
    b = specmod.load(write_spec(tmp_path, spec_toml() + "# b\n", "b.toml"))
    assert a.sha256 != b.sha256
    assert a.cages == b.cages


def test_loads_hashes_the_text_unless_told() -> None:
    """loads() hashes the UTF-8 text, or keeps the digest it is given."""
    text = spec_toml()
    assert specmod.loads(text).sha256 == hashlib.sha256(text.encode()).hexdigest()
    assert specmod.loads(text, sha256="abc").sha256 == "abc"
    assert specmod.loads(text).source == "<string>"


def test_bundled_sha256(bundled: CageSpec) -> None:
    """The bundled spec's digest is that of the packaged file."""
    assert bundled.sha256 == hashlib.sha256(BUNDLED_SPEC.read_bytes()).hexdigest()


# ---------------------------------------------------------------- resolving


def test_resolve_default_and_by_name(bundled: CageSpec) -> None:
    """resolve(None) and resolve("kuutti2021") give the bundled file."""
    by_name = specmod.resolve("kuutti2021")
    assert bundled.name == by_name.name == "kuutti2021"
    assert bundled.cages == by_name.cages
    assert Path(bundled.source) == BUNDLED_SPEC
    assert Path(by_name.source) == BUNDLED_SPEC
    assert "kuutti2021" in specmod.bundled_names()
    assert specmod.bundled_path() == BUNDLED_SPEC


def test_resolve_paths(tmp_path: Path) -> None:
    """A path (str or Path) is read as a file, before any bundled lookup."""
    assert specmod.resolve(str(CLEAN_SPEC)).name == "clean"
    assert specmod.resolve(CLEAN_SPEC).name == "clean"
    # a file named like a bundled spec, in the working directory, wins
    path = write_spec(tmp_path, spec_toml(name='"local"'), "kuutti2021")
    assert specmod.resolve(str(path)).name == "local"


def test_resolve_unknown_bundled_name() -> None:
    """A bare name that is not bundled is a SpecError listing the bundled names."""
    with pytest.raises(SpecError) as info:
        specmod.resolve("no_such_cages")
    assert info.value.source == "no_such_cages"
    assert info.value.field is None
    assert "kuutti2021" in info.value.problem


def test_spec_error_is_an_input_error() -> None:
    """SpecError is the CLI's InputError, and its str is the one-line message."""
    err = SpecError("f.toml", "cage[0].segments[2].upto", "bounds must be strictly ascending")
    assert isinstance(err, InputError)
    assert str(err) == "f.toml: cage[0].segments[2].upto: bounds must be strictly ascending"
    assert SpecError("f.toml", None, "no such file").line() == "f.toml: no such file"


# ---------------------------------------------------------------- the paper


def test_bundled_spec_is_the_paper(bundled: CageSpec) -> None:
    """The bundled spec is eq. (11)-(12) of Kuutti et al. 2021, number for number:

    b_TH  = 1 (TH <= 0.5), -TH + 1.5 (<= 1.0), -0.5 TH + 1 (<= 1.6), 0 above;
    b_TTC = 1 (TTC <= 1.0), -TTC + 2 (<= 1.5), -0.5 TTC + 1.25 (<= 2.5), 0 above.
    """
    expected = (
        Cage("TH", Metric.TIME_HEADWAY, F(0), (
            Segment(F(1, 2), F(0), F(1)),
            Segment(F(1), F(-1), F(3, 2)),
            Segment(F(8, 5), F(-1, 2), F(1)),
        )),
        Cage("TTC", Metric.TIME_TO_COLLISION, F(0), (
            Segment(F(1), F(0), F(1)),
            Segment(F(3, 2), F(-1), F(2)),
            Segment(F(5, 2), F(-1, 2), F(5, 4)),
        )),
    )
    assert bundled.name == "kuutti2021"
    assert bundled.cages == expected
    for cage in bundled.cages:
        for seg in cage.segments:
            for x in (seg.upto, seg.slope, seg.intercept):
                assert type(x) is Fraction


def test_clean_spec_is_continuous_variant(clean: CageSpec, bundled: CageSpec) -> None:
    """The test suite's clean spec differs from the paper only in TH's last segment,
    which ends at (1.6, 0) instead of (1.6, 0.2)."""
    th = clean.cage("TH")
    assert th.segments[:2] == bundled.cage("TH").segments[:2]
    assert th.segments[2] == Segment(F(8, 5), F(-5, 6), F(4, 3))
    assert th.segments[2].value_at(F(1)) == F(1, 2)
    assert th.segments[2].value_at(F(8, 5)) == 0
    assert clean.cage("TTC") == bundled.cage("TTC")
