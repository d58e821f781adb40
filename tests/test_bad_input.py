"""Every kind of bad input, twice: through the library (``spec.load`` raises a
SpecError naming the field) and through the command line (exit code 2, exactly
one line on stderr naming file, field and problem, never a traceback)."""

from __future__ import annotations

import subprocess
from dataclasses import dataclass
from pathlib import Path

import pytest

from cageverify import spec as specmod
from cageverify.errors import SpecError
from tests.conftest import (
    TH_SEGMENTS,
    TTC_SEGMENTS,
    cage_toml,
    run_cli,
    segment,
    spec_toml,
    stderr_lines,
    write_spec,
)


@dataclass(frozen=True)
class Bad:
    """A malformed spec file and what the error must say about it."""

    id: str
    content: str | bytes
    field: str | None  # the SpecError's field (None: about the whole file)
    problem: str  # a phrase the problem must contain (case-insensitive)
    cli: bool = True  # also run through the CLI (False: a variant covered by the library test only)


def _seg2(**kw: str) -> str:
    """The paper's TH cage with its third segment (index 2) rewritten."""
    args = {"upto": "1.6", "slope": "-0.5", "intercept": "1"} | kw
    omit = [k for k, v in args.items() if v == "<omit>"]
    extra = args.pop("extra", "")
    vals = {k: v for k, v in args.items() if k in ("upto", "slope", "intercept")}
    return spec_toml([cage_toml(segments=[*TH_SEGMENTS[:2], segment(**vals, omit=omit, extra=extra)])])


def _cage1(**kw: str) -> str:
    """A valid TH cage, then a TTC cage (index 1) with keyword overrides."""
    args = {"name": '"TTC"', "metric": '"time_to_collision"', "above": "0"} | kw
    omit = [k for k, v in args.items() if v == "<omit>"]
    return spec_toml([cage_toml(), cage_toml(args["name"], args["metric"], args["above"],
                                              TTC_SEGMENTS, omit=omit, extra=args.get("extra", ""))])


CASES: list[Bad] = [
    Bad("unparsable_toml", 'name = "x"\n[[cage]\nname = "TH"\n', None, "not valid TOML"),
    Bad("unterminated_string", 'name = "x\n', None, "not valid TOML", cli=False),
    Bad("missing_name", spec_toml(omit=["name"]), "name", "missing required key"),
    Bad("missing_cage", spec_toml(omit=["cage"]), "cage", "missing required key"),
    Bad("unknown_top_key", spec_toml(extra_top="colour = 1"), "colour", "unknown key"),
    Bad("unknown_cage_key", _cage1(extra='kind = "soft"'), "cage[1].kind", "unknown key"),
    Bad("unknown_segment_key", _seg2(extra="slop = 1"), "cage[0].segments[2].slop", "unknown key"),
    Bad("missing_upto", _seg2(upto="<omit>"), "cage[0].segments[2].upto", "missing required key"),
    Bad("missing_slope", _seg2(slope="<omit>"), "cage[0].segments[2].slope", "missing required key"),
    Bad("missing_intercept", _seg2(intercept="<omit>"), "cage[0].segments[2].intercept",
        "missing required key"),
    Bad("missing_above", _cage1(above="<omit>"), "cage[1].above", "missing required key"),
    Bad("missing_metric", _cage1(metric="<omit>"), "cage[1].metric", "missing required key"),
    Bad("missing_cage_name", _cage1(name="<omit>"), "cage[1].name", "missing required key", cli=False),
    Bad("missing_segments", spec_toml([cage_toml(omit=["segments"])]), "cage[0].segments",
        "missing required key", cli=False),
    Bad("string_abc", _seg2(upto='"abc"'), "cage[0].segments[2].upto", "not a number"),
    Bad("empty_string", _seg2(slope='""'), "cage[0].segments[2].slope", "not a number", cli=False),
    Bad("boolean", _seg2(slope="true"), "cage[0].segments[2].slope", "boolean"),
    Bad("boolean_above", _cage1(above="false"), "cage[1].above", "boolean", cli=False),
    Bad("array", _seg2(intercept="[1]"), "cage[0].segments[2].intercept", "expected a number"),
    Bad("table", _seg2(intercept="{ x = 1 }"), "cage[0].segments[2].intercept", "expected a number", cli=False),
    Bad("toml_nan", _seg2(upto="nan"), "cage[0].segments[2].upto", "non-finite"),
    Bad("toml_neg_nan", _seg2(slope="-nan"), "cage[0].segments[2].slope", "non-finite", cli=False),
    Bad("toml_inf", _seg2(upto="inf"), "cage[0].segments[2].upto", "non-finite"),
    Bad("toml_pos_inf", _cage1(above="+inf"), "cage[1].above", "non-finite", cli=False),
    Bad("toml_neg_inf", _seg2(intercept="-inf"), "cage[0].segments[2].intercept", "non-finite"),
    Bad("string_nan", _seg2(upto='"nan"'), "cage[0].segments[2].upto", "non-finite"),
    Bad("string_NaN", _seg2(slope='"NaN"'), "cage[0].segments[2].slope", "non-finite", cli=False),
    Bad("string_inf", _seg2(intercept='"inf"'), "cage[0].segments[2].intercept", "non-finite"),
    Bad("string_neg_infinity", _cage1(above='"-Infinity"'), "cage[1].above", "non-finite", cli=False),
    Bad("bounds_equal", _seg2(upto="1.0"), "cage[0].segments[2].upto", "strictly ascending"),
    Bad("bounds_equal_exact", _seg2(upto='"1/1"'), "cage[0].segments[2].upto", "strictly ascending", cli=False),
    Bad("bounds_decreasing", _seg2(upto="0.75"), "cage[0].segments[2].upto", "strictly ascending"),
    Bad("bounds_decreasing_first",
        spec_toml([cage_toml(segments=[segment("2"), segment("1")])]),
        "cage[0].segments[1].upto", "strictly ascending"),
    Bad("no_segments", spec_toml([cage_toml(segments=[])]), "cage[0].segments", "at least one segment"),
    Bad("segments_not_array", spec_toml([cage_toml(segments=[]).replace("[]", "3")]),
        "cage[0].segments", "expected an array", cli=False),
    Bad("segment_not_table", spec_toml([cage_toml(segments=["1"])]), "cage[0].segments[0]",
        "expected a table", cli=False),
    Bad("unknown_metric", _cage1(metric='"time_gap"'), "cage[1].metric", "unknown metric"),
    Bad("metric_wrong_case", _cage1(metric='"TIME_HEADWAY"'), "cage[1].metric", "unknown metric", cli=False),
    Bad("duplicate_cage_names", _cage1(name='"TH"'), "cage[1].name", "duplicate cage name"),
    Bad("empty_cage_name", _cage1(name='""'), "cage[1].name", "must not be empty", cli=False),
    Bad("cage_name_int", _cage1(name="3"), "cage[1].name", "expected a string", cli=False),
    Bad("spec_name_int", spec_toml(name="7"), "name", "expected a string", cli=False),
    Bad("description_int", spec_toml(extra_top="description = 1"), "description", "expected a string", cli=False),
    Bad("zero_denominator", _seg2(slope='"1/0"'), "cage[0].segments[2].slope", "zero denominator"),
    Bad("zero_denominator_neg", _cage1(above='"-3/0"'), "cage[1].above", "zero denominator", cli=False),
    Bad("empty_cage_array", spec_toml(omit=["cage"], extra_top="cage = []"), "cage",
        "at least one cage"),
    Bad("cage_not_array", spec_toml(omit=["cage"], extra_top="cage = 1"), "cage",
        "expected an array", cli=False),
    Bad("non_utf8", spec_toml().encode() + b"# caf\xe9\n", None, "not UTF-8"),
    Bad("non_utf8_bom16", "\ufeffname".encode("utf-16"), None, "not UTF-8", cli=False),
]


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_load_raises_spec_error(case: Bad, tmp_path: Path) -> None:
    """spec.load raises a SpecError naming the file and the exact field."""
    path = write_spec(tmp_path, case.content)
    with pytest.raises(SpecError) as info:
        specmod.load(path)
    err = info.value
    assert err.source == str(path)
    assert err.field == case.field
    assert case.problem.lower() in err.problem.lower()
    assert "\n" not in str(err)


@pytest.mark.parametrize("case", [c for c in CASES if isinstance(c.content, str)],
                         ids=[c.id for c in CASES if isinstance(c.content, str)])
def test_loads_raises_spec_error(case: Bad) -> None:
    """spec.loads on the same text gives the same field, with the given source."""
    assert isinstance(case.content, str)
    with pytest.raises(SpecError) as info:
        specmod.loads(case.content, "mem.toml")
    assert info.value.source == "mem.toml"
    assert info.value.field == case.field
    assert case.problem.lower() in info.value.problem.lower()


def check_one_line_error(proc: subprocess.CompletedProcess[str], names: list[str]) -> str:
    """Exit code 2, a single stderr line containing every one of ``names``, and
    no traceback anywhere. Returns that line."""
    assert "Traceback" not in proc.stderr + proc.stdout
    assert proc.returncode == 2, proc.stderr
    lines = stderr_lines(proc)
    assert len(lines) == 1, proc.stderr
    assert proc.stderr.count("\n") == 1, repr(proc.stderr)
    for n in names:
        assert n in lines[0], (n, lines[0])
    return lines[0]


def _assert_one_line_error(proc_args: tuple[str, ...], names: list[str], cwd: Path | None = None
                           ) -> str:
    """Run the CLI and apply check_one_line_error."""
    return check_one_line_error(run_cli(*proc_args, cwd=cwd), names)


CLI_CASES = [c for c in CASES if c.cli]

CliRuns = dict[str, tuple[Path, subprocess.CompletedProcess[str]]]


@pytest.fixture(scope="module")
def cli_runs(tmp_path_factory: pytest.TempPathFactory) -> CliRuns:
    """`cageverify prove FILE` on every CLI case (in this process: see conftest.run_cli)."""
    root = tmp_path_factory.mktemp("bad_specs")

    def one(case: Bad) -> tuple[str, tuple[Path, subprocess.CompletedProcess[str]]]:
        d = root / case.id
        d.mkdir()
        path = write_spec(d, case.content)
        return case.id, (path, run_cli("prove", str(path)))

    return dict(one(c) for c in CLI_CASES)


@pytest.mark.parametrize("case", CLI_CASES, ids=[c.id for c in CLI_CASES])
def test_cli_prove_bad_spec(case: Bad, cli_runs: CliRuns) -> None:
    """`cageverify prove FILE`: exit 2, one line: file, field, problem."""
    path, proc = cli_runs[case.id]
    names = [str(path)] + ([case.field] if case.field else [])
    line = check_one_line_error(proc, names)
    assert case.problem.lower() in line.lower()
    if case.field:  # "FILE: FIELD: problem", in that order
        assert line.index(str(path)) < line.index(f": {case.field}: ")


def test_cli_nonexistent_file(tmp_path: Path) -> None:
    """A path that does not exist: exit 2, one line naming it."""
    missing = tmp_path / "nowhere" / "missing.toml"
    with pytest.raises(SpecError) as info:
        specmod.resolve(str(missing))
    assert info.value.field is None
    with pytest.raises(SpecError):
        specmod.load(missing)
    line = _assert_one_line_error(("prove", str(missing)), [str(missing)])
    assert "no such file" in line


def test_cli_nonexistent_relative_file(tmp_path: Path) -> None:
    """A relative .toml name that does not exist is a missing file, not a bundled name."""
    line = _assert_one_line_error(("prove", "missing.toml"), ["missing.toml"], cwd=tmp_path)
    assert "no such file" in line


def test_cli_unknown_bundled_name(tmp_path: Path) -> None:
    """A bare name that is neither a file nor bundled: exit 2, one line listing the bundled specs."""
    line = _assert_one_line_error(("prove", "kuutti2099"), ["kuutti2099"], cwd=tmp_path)
    assert "no bundled spec" in line
    assert "kuutti2021" in line


def test_cli_directory_instead_of_file(tmp_path: Path) -> None:
    """A directory is reported as a folder where a file belongs, in one line."""
    with pytest.raises(SpecError) as info:
        specmod.load(tmp_path)
    assert "is a folder, expected a file" in info.value.problem
    _assert_one_line_error(("prove", str(tmp_path)), [str(tmp_path), "is a folder"])


def test_cli_long_path_is_not_wrapped(tmp_path: Path) -> None:
    """A message far wider than a terminal still comes out as one line."""
    deep = tmp_path / ("d" * 90) / ("e" * 90)
    deep.mkdir(parents=True)
    path = write_spec(deep, _seg2(upto="0.75"), "s" * 60 + ".toml")
    _assert_one_line_error(("prove", str(path)), [str(path), "cage[0].segments[2].upto"])


def test_cli_markup_in_path_is_printed_verbatim(tmp_path: Path) -> None:
    """Square brackets in a file name are text, not rich markup."""
    d = tmp_path / "[bold]x"
    d.mkdir()
    path = write_spec(d, spec_toml(omit=["name"]))
    _assert_one_line_error(("prove", str(path)), [str(path), "name: missing required key"])


def test_cli_plot_bad_suffix(tmp_path: Path) -> None:
    """`cageverify plot -o x.jpg`: exit 2, one line naming the output file; nothing written."""
    out = tmp_path / "x.jpg"
    line = _assert_one_line_error(("plot", "-o", str(out)), [str(out)])
    assert ".png" in line
    assert not out.exists()


def test_cli_plot_no_suffix(tmp_path: Path) -> None:
    """An output name without a suffix is refused the same way."""
    _assert_one_line_error(("plot", "-o", str(tmp_path / "figure")), [str(tmp_path / "figure")])


def test_cli_plot_bad_spec(tmp_path: Path) -> None:
    """`cageverify plot BADSPEC`: the same one-line spec error as prove."""
    path = write_spec(tmp_path, _seg2(upto="0.75"))
    _assert_one_line_error(("plot", str(path), "-o", str(tmp_path / "x.png")),
                           [str(path), "cage[0].segments[2].upto", "strictly ascending"])
    assert not (tmp_path / "x.png").exists()


def test_cli_unknown_option_is_usage_error() -> None:
    """A usage error exits 2 without a traceback."""
    proc = run_cli("prove", "--no-such-option")
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr + proc.stdout


# ------------------------------------------------------------ found bugs
# Each test below fails because of a bug in cageverify (see the report).


@pytest.mark.parametrize(("text", "field"), [
    (spec_toml(name="1.5"), "name"),
    (_cage1(name="2.5"), "cage[1].name"),
    (spec_toml(extra_top="description = 0.5"), "description"),
], ids=["spec_name", "cage_name", "description"])
def test_float_is_not_a_string(text: str, field: str) -> None:
    """A TOML float where a string belongs is an error, like an integer there is.

    BUG: spec.py keeps TOML floats as a ``str`` subclass (_FloatLiteral), so
    ``_string`` and the description check accept ``name = 1.5`` as the name "1.5".
    """
    with pytest.raises(SpecError) as info:
        specmod.loads(text)
    assert info.value.field == field


def test_float_type_named_as_float_in_messages() -> None:
    """The message names TOML's type ("float"), not an internal class name.

    BUG: ``segments = 1.5`` says "got _FloatLiteral".
    """
    text = spec_toml([cage_toml(segments=[]).replace("[]", "1.5")])
    with pytest.raises(SpecError) as info:
        specmod.loads(text)
    assert info.value.field == "cage[0].segments"
    assert "_FloatLiteral" not in info.value.problem
    assert "float" in info.value.problem


def test_cli_number_beyond_float64_is_an_input_error(tmp_path: Path) -> None:
    """A bound such as 1e400 is finite as written but no float64 can hold it; the
    runtime evaluates in float64, so it must be refused as bad input (exit 2, one line).

    BUG: spec.loads accepts it, then `cageverify prove` dies with an OverflowError
    traceback (ops.NumpyOps.const: float(Fraction(10**400))) and exit code 1.
    """
    path = write_spec(tmp_path, _seg2(upto="1e400"))
    _assert_one_line_error(("prove", str(path)), [str(path), "cage[0].segments[2].upto"])


def test_cli_emoji_code_in_key_is_printed_verbatim(tmp_path: Path) -> None:
    """The error line names an unknown key exactly as written.

    BUG: the CLI printed its error line with rich's emoji substitution on, so a key
    ``":thumbs_up:"`` is reported as the 👍 character.
    """
    path = write_spec(tmp_path, spec_toml(extra_top='":thumbs_up:" = 1'))
    _assert_one_line_error(("prove", str(path)), [str(path), ":thumbs_up:", "unknown key"])


def test_cli_newline_in_key_still_one_line(tmp_path: Path) -> None:
    """A quoted key holding a newline must not split the error over two lines.

    BUG: the field is printed raw, so the message spans two lines.
    """
    path = write_spec(tmp_path, spec_toml(extra_top='"a\\nb" = 1'))
    _assert_one_line_error(("prove", str(path)), [str(path), "unknown key"])


@pytest.mark.parametrize("args", [
    ("prove", "--smtlib", "{file}"),
    ("prove", "--ledger", "{file}"),
    ("plot", "-o", "{file}/x.png"),
], ids=["smtlib_dir_is_a_file", "ledger_dir_is_a_file", "plot_dir_is_a_file"])
def test_cli_unwritable_output_is_an_input_error(tmp_path: Path, args: tuple[str, ...]) -> None:
    """An output location that cannot be a directory (an existing file) is bad
    input: exit 2 and one line naming it.

    BUG: io.atomic_write_bytes / plot.plot_spec call Path.mkdir unguarded, so the
    CLI dies with a FileExistsError / NotADirectoryError traceback and exit code 1
    (which means "refuted").
    """
    blocker = tmp_path / "afile"
    blocker.write_text("not a directory\n")
    argv = tuple(a.format(file=blocker) for a in args)
    _assert_one_line_error(argv, [str(blocker)])
