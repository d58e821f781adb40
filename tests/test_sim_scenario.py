"""Scenario files: the bundled ones load and drive as described; bad ones are input errors.

The bundled scenarios live in ``cageverify/scenarios/``. Each bad file below
has one flaw, and the error must name that field (``lead.points[1].t_s``),
both from the library (:class:`~cageverify.sim.scenario.ScenarioError`) and
from ``cageverify simulate --scenario`` (exit 2, one stderr line, no traceback).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from cageverify.errors import InputError
from cageverify.sim import scenario as scenmod
from cageverify.sim.policies import IDMPolicy
from cageverify.sim.rollout import rollout
from cageverify.sim.scenario import ScenarioError
from cageverify.sim.vector import VectorFollowing
from tests.conftest import REPO, run_cli, stderr_lines

SCENARIO_DIR = REPO / "cageverify" / "scenarios"
BUNDLED = {p.stem: p for p in sorted(SCENARIO_DIR.glob("*.toml"))}
DT = 0.04

VALID = """\
name = "test"
description = "a valid scenario"
duration_s = 10.0
friction = 0.8

[initial]
gap_m = 50.0
v_host_mps = 25.0
v_lead_mps = 25.0
a_host_mps2 = 0.0

[lead]
profile = "acceleration"
points = [
  { t_s = 0.0, value = 0.0 },
  { t_s = 2.0, value = -3.0 },
]
"""


# ---------------------------------------------------------------- bundled scenarios


def test_bundled_scenarios_present() -> None:
    assert set(BUNDLED) >= {"lead_emergency_stop", "cut_in", "slow_lead"}


@pytest.mark.parametrize("name", sorted(BUNDLED))
def test_bundled_scenario_loads(name: str) -> None:
    """Each bundled file is valid, named after its file, and survives to_toml/loads."""
    s = scenmod.load(BUNDLED[name])
    assert s.name == name
    assert s.description
    assert s.source == str(BUNDLED[name])
    again = scenmod.loads(s.to_toml(), "<again>")
    assert dataclasses.replace(again, source=s.source) == s


def test_lead_emergency_stop_as_described() -> None:
    """Both at 25 m/s, 2 s headway (50 m), mu 0.8; the lead holds 25 m/s for 2 s, then
    brakes at -6 m/s^2 and is at rest 25 / 6 = 4.17 s later, from t = 6.17 s on."""
    s = scenmod.load(BUNDLED["lead_emergency_stop"])
    assert (s.gap_m, s.v_host_mps, s.v_lead_mps, s.friction) == (50.0, 25.0, 25.0, 0.8)
    assert s.gap_m / s.v_host_mps == 2.0
    accel = s.lead_accel(DT)
    assert accel.size == s.steps(DT) == 500
    assert (accel[:50] == 0).all() and (accel[50:] == -6.0).all()
    vec = VectorFollowing(1)
    obs = vec.reset(None, scenarios=[s])
    idm = IDMPolicy()
    lead = []
    while not vec.done[0]:
        obs, *_ = vec.step(idm(obs))
        lead.append(float(vec.v_lead[0]))
    assert not vec.collided[0]
    assert lead[49] == 25.0  # still cruising at step 49 (t = 2 s)
    assert lead[50] == pytest.approx(25.0 - 6.0 * DT)
    stop = next(i for i, v in enumerate(lead) if v == 0.0)
    assert (stop + 1) * DT == pytest.approx(2.0 + 25.0 / 6.0, abs=DT)
    assert lead[-1] == 0.0


def test_cut_in_as_described() -> None:
    """8 m at 25 m/s: TH = 0.32 s, inside the TH cage's full-braking level (TH <= 0.5)."""
    s = scenmod.load(BUNDLED["cut_in"])
    assert (s.gap_m, s.v_host_mps) == (8.0, 25.0)
    vec = VectorFollowing(1)
    vec.reset(None, scenarios=[s])
    _obs, _r, _t, _tr, info = vec.step(np.array([0.5]))
    assert info["th_s"][0] == pytest.approx(0.32)
    assert info["cage:TH"][0] == 1.0 and info["brake"][0] == 1.0 and info["intervened"][0]


def test_slow_lead_as_described() -> None:
    """A speed profile: the lead goes 25 -> 15 m/s linearly over 10 s (-1 m/s^2), then holds."""
    s = scenmod.load(BUNDLED["slow_lead"])
    assert s.profile == "speed"
    accel = s.lead_accel(DT)
    np.testing.assert_allclose(accel[:250], -1.0, rtol=1e-9)
    np.testing.assert_allclose(accel[251:], 0.0, atol=1e-9)
    vec = VectorFollowing(1)
    obs = vec.reset(None, scenarios=[s])
    idm = IDMPolicy()
    while not vec.done[0]:
        obs, *_ = vec.step(idm(obs))
    assert vec.t[0] == 750 and not vec.collided[0]
    assert vec.v_lead[0] == pytest.approx(15.0, abs=1e-9)
    assert vec.v[0] == pytest.approx(15.0, abs=0.5)  # the IDM has settled behind it


def test_bundled_scenarios_roll_out_without_collision() -> None:
    """IDM under the cage through all bundled scenarios: each runs its full duration."""
    scens = [scenmod.load(p) for p in BUNDLED.values()]
    rows = rollout(IDMPolicy(), scenarios=scens)
    for s, r in zip(scens, rows, strict=True):
        assert r.scenario == s.name
        assert r.steps == s.steps(DT)
        assert not r.collided


def test_cli_simulate_bundled_scenarios(tmp_path: Path) -> None:
    """`cageverify simulate --scenario A --scenario B ... --json --out DIR`: exit 0, one
    summary and one trace per scenario."""
    args: list[str | Path] = ["simulate"]
    for p in BUNDLED.values():
        args += ["--scenario", p]
    proc = run_cli(*args, "--json", "--out", tmp_path)
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert [d["scenario"] for d in doc] == list(BUNDLED)
    assert all(not d["collided"] for d in doc)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(f"{n}.parquet" for n in BUNDLED)


def test_to_toml_round_trips_quotes() -> None:
    """A description (or name) with a double quote or a backslash is valid TOML in the file;
    to_toml (which the trace metadata stores) must write it back as valid TOML too."""
    s = scenmod.loads(VALID.replace('"a valid scenario"', r'"the \"cut-in\" case, C:\\x"'))
    assert s.description == 'the "cut-in" case, C:\\x'
    again = scenmod.loads(s.to_toml())
    assert again.description == s.description


# ---------------------------------------------------------------- bad scenario files

_INITIAL = "[initial]\ngap_m = 50.0\nv_host_mps = 25.0\nv_lead_mps = 25.0\na_host_mps2 = 0.0\n"
_POINTS = "points = [\n  { t_s = 0.0, value = 0.0 },\n  { t_s = 2.0, value = -3.0 },\n]"

#: (id, replace this text of VALID, with this, the field the error must name; None: bad TOML)
BAD: list[tuple[str, str, str, str | None]] = [
    ("missing_name", 'name = "test"\n', "", "name"),
    ("missing_duration", "duration_s = 10.0\n", "", "duration_s"),
    ("missing_friction", "friction = 0.8\n", "", "friction"),
    ("missing_initial", _INITIAL, "", "initial"),
    ("missing_gap", "gap_m = 50.0\n", "", "initial.gap_m"),
    ("missing_v_lead", "v_lead_mps = 25.0\n", "", "initial.v_lead_mps"),
    ("missing_profile", 'profile = "acceleration"\n', "", "lead.profile"),
    ("missing_points", _POINTS, "", "lead.points"),
    ("missing_point_value", "{ t_s = 2.0, value = -3.0 }", "{ t_s = 2.0 }", "lead.points[1].value"),
    ("unknown_top", "friction = 0.8\n", "friction = 0.8\nseed = 3\n", "seed"),
    ("unknown_initial", "gap_m = 50.0\n", "gap_m = 50.0\ngap_ft = 164.0\n", "initial.gap_ft"),
    ("unknown_lead", 'profile = "acceleration"\n', 'profile = "acceleration"\nunits = "si"\n', "lead.units"),
    ("unknown_point", "{ t_s = 2.0, value = -3.0 }", "{ t_s = 2.0, value = -3.0, jerk = 1 }",
     "lead.points[1].jerk"),
    ("string_duration", "duration_s = 10.0", 'duration_s = "10"', "duration_s"),
    ("bool_friction", "friction = 0.8", "friction = true", "friction"),
    ("string_gap", "gap_m = 50.0", 'gap_m = "50 m"', "initial.gap_m"),
    ("array_speed", "v_host_mps = 25.0", "v_host_mps = [25.0]", "initial.v_host_mps"),
    ("string_point_time", "{ t_s = 2.0, value = -3.0 }", '{ t_s = "2", value = -3.0 }', "lead.points[1].t_s"),
    ("nan_gap", "gap_m = 50.0", "gap_m = nan", "initial.gap_m"),
    ("inf_duration", "duration_s = 10.0", "duration_s = inf", "duration_s"),
    ("neg_inf_value", "value = -3.0", "value = -inf", "lead.points[1].value"),
    ("nan_point_time", "{ t_s = 2.0,", "{ t_s = nan,", "lead.points[1].t_s"),
    ("negative_gap", "gap_m = 50.0", "gap_m = -1.0", "initial.gap_m"),
    ("zero_gap", "gap_m = 50.0", "gap_m = 0.0", "initial.gap_m"),
    ("negative_speed", "v_host_mps = 25.0", "v_host_mps = -0.5", "initial.v_host_mps"),
    ("speed_too_high", "v_lead_mps = 25.0", "v_lead_mps = 81.0", "initial.v_lead_mps"),
    ("zero_duration", "duration_s = 10.0", "duration_s = 0", "duration_s"),
    ("times_descending", _POINTS, "points = [\n  { t_s = 0.0, value = 0.0 },\n  { t_s = 5.0, value = -3.0 },\n"
     "  { t_s = 3.0, value = 0.0 },\n]", "lead.points[2].t_s"),
    ("times_equal", "{ t_s = 2.0,", "{ t_s = 0.0,", "lead.points[1].t_s"),
    ("first_not_at_zero", "{ t_s = 0.0,", "{ t_s = 0.5,", "lead.points[0].t_s"),
    ("negative_time", "{ t_s = 0.0,", "{ t_s = -1.0,", "lead.points[0].t_s"),
    ("unknown_profile", 'profile = "acceleration"', 'profile = "jerk"', "lead.profile"),
    ("accel_out_of_range", "value = -3.0", "value = -20.0", "lead.points[1].value"),
    ("speed_profile_negative", 'profile = "acceleration"', 'profile = "speed"', "lead.points[1].value"),
    ("empty_points", _POINTS, "points = []", "lead.points"),
    ("points_not_array", _POINTS, "points = 3", "lead.points"),
    ("point_not_table", "{ t_s = 0.0, value = 0.0 }", "0.0", "lead.points[0]"),
    ("initial_not_table", _INITIAL, "initial = 5\n", "initial"),
    ("friction_zero", "friction = 0.8", "friction = 0", "friction"),
    ("friction_negative", "friction = 0.8", "friction = -0.1", "friction"),
    ("friction_too_high", "friction = 0.8", "friction = 1.5", "friction"),
    ("empty_name", 'name = "test"', 'name = "  "', "name"),
    ("name_not_string", 'name = "test"', "name = 3", "name"),
    ("description_not_string", 'description = "a valid scenario"', "description = 1", "description"),
    ("bad_toml", 'name = "test"', "name = ", None),
    ("duplicate_key", "friction = 0.8\n", "friction = 0.8\nfriction = 0.9\n", None),
]

def bad_text(old: str, new: str) -> str:
    assert old in VALID, old
    return VALID.replace(old, new, 1)


def test_valid_base_loads() -> None:
    """The base every bad case edits is itself valid (so each case has exactly one flaw)."""
    s = scenmod.loads(VALID)
    assert s.times_s == (0.0, 2.0) and s.values == (0.0, -3.0)


@pytest.mark.parametrize(("old", "new", "field"), [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_bad_scenario_raises_scenario_error(old: str, new: str, field: str | None, tmp_path: Path) -> None:
    """load() and loads() raise ScenarioError (an InputError) naming the file and the field."""
    path = tmp_path / "bad.toml"
    path.write_text(bad_text(old, new), encoding="utf-8")
    with pytest.raises(ScenarioError) as info:
        scenmod.load(path)
    err = info.value
    assert isinstance(err, InputError)
    assert err.field == field
    assert err.source == str(path)
    line = str(err)
    assert line.startswith(f"{path}: ")
    if field is not None:
        assert f": {field}: " in line
    else:
        assert "TOML" in line
    assert "\n" not in line
    with pytest.raises(ScenarioError):
        scenmod.loads(bad_text(old, new))


def test_load_nonexistent_and_non_utf8(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="no such file") as info:
        scenmod.load(tmp_path / "nope.toml")
    assert info.value.field is None
    p = tmp_path / "latin1.toml"
    p.write_bytes(VALID.replace("a valid scenario", "caf\xe9").encode("latin-1"))
    with pytest.raises(ScenarioError, match="UTF-8"):
        scenmod.load(p)


CLI_CASES = ["missing_gap", "nan_gap", "times_descending", "unknown_profile", "friction_too_high", "bad_toml"]


@pytest.mark.parametrize("case", CLI_CASES)
def test_cli_simulate_bad_scenario(case: str, tmp_path: Path) -> None:
    """`cageverify simulate --scenario BAD.toml`: exit 2, exactly one stderr line naming
    the file and the field, no traceback, nothing on stdout, no trace written."""
    _id, old, new, field = next(b for b in BAD if b[0] == case)
    path = tmp_path / f"{case}.toml"
    path.write_text(bad_text(old, new), encoding="utf-8")
    proc = run_cli("simulate", "--scenario", path, "--out", tmp_path / "traces")
    assert proc.returncode == 2, proc.stdout + proc.stderr
    lines = stderr_lines(proc)
    assert len(lines) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    assert str(path) in lines[0]
    assert (field or "not valid TOML") in lines[0]
    assert proc.stdout == ""
    assert not (tmp_path / "traces").exists()


def test_cli_simulate_nonexistent_scenario(tmp_path: Path) -> None:
    proc = run_cli("simulate", "--scenario", tmp_path / "nope.toml")
    assert proc.returncode == 2
    lines = stderr_lines(proc)
    assert len(lines) == 1 and "nope.toml" in lines[0] and "Traceback" not in proc.stderr


@pytest.mark.parametrize("name", ["../../outside", "a/b", "..", "x\x00y", "\x1b[2Jwipe", "evil\u202etxt.exe", "",
                                  "x" * 129])
def test_a_scenario_name_that_is_not_one_safe_file_name_is_refused(name: str, tmp_path: Path) -> None:
    """The name names the scenario's trace file: a name that climbs out of the output folder,
    holds a separator, a NUL or a control character is refused on the field, never used."""
    text = VALID.replace('name = "test"', f"name = {json.dumps(name)}")
    assert text != VALID
    with pytest.raises(ScenarioError) as info:
        scenmod.loads(text, "s.toml")
    assert info.value.field == "name"


def test_cli_simulate_never_writes_outside_its_output_folder(tmp_path: Path) -> None:
    """`name = "../../outside"` wrote ../../outside.parquet beside -o; now exit 2 and nothing written."""
    work = tmp_path / "a" / "b"
    work.mkdir(parents=True)
    path = work / "evil.toml"
    path.write_text(VALID.replace('name = "test"', 'name = "../../outside"'))
    proc = run_cli("simulate", "--scenario", path, "--out", work / "traces")
    assert proc.returncode == 2, proc.stderr
    lines = stderr_lines(proc)
    assert len(lines) == 1 and "name" in lines[0] and "evil.toml" in lines[0], lines
    assert not list(tmp_path.rglob("*.parquet"))


def test_rollout_refuses_a_trace_name_that_is_not_a_file_name(tmp_path: Path) -> None:
    """A Scenario built in code goes through the same check where its name becomes a path."""
    base = scenmod.loads(VALID, "s.toml")
    evil = dataclasses.replace(base, name="../escape")
    with pytest.raises(InputError, match="cannot name a file"):
        rollout(IDMPolicy(), scenarios=[evil], trace_dir=tmp_path / "t")
    assert not (tmp_path / "escape.parquet").exists()
