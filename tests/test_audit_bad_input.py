"""The trace auditor on malformed input, and chunked reading.

A trace the auditor cannot trust is an input error, not a verdict: the library
raises :class:`~cageverify.audit.TraceError` naming the file and, where there
is one, the column and row (or metadata field); ``cageverify audit`` exits 2
with one stderr line and no traceback. (Exit 1 would claim a violation was
found; a traceback would be a bug in cageverify.)

Chunked reading (``chunk_rows``) must change nothing: the same counts, the same
violations and the same summary, also for defects on either side of a chunk
boundary.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from cageverify.audit import CHECKS, TraceError, audit
from cageverify.errors import InputError
from cageverify.sim.rollout import rollout
from cageverify.sim.vector import SimConfig
from cageverify.spec import resolve
from cageverify.trace import META_KEY, read_meta
from tests.conftest import run_cli, stderr_lines

DT = 0.04
Table = dict[str, np.ndarray]


def gas(obs: np.ndarray) -> np.ndarray:
    return np.ones(np.asarray(obs).reshape(-1, 4).shape[0])


@pytest.fixture(scope="module")
def clean(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Full throttle under the cage, 2500 steps (interventions on many of them)."""
    d = tmp_path_factory.mktemp("clean")
    rows = rollout(gas, seeds=[0], trace_dir=d, config=SimConfig(episode_steps=2500))
    path = Path(rows[0].trace or "")
    assert audit(path).clean
    return path


def rewrite(src: Path, dst: Path, *, edit: Callable[[Table], None] | None = None,
            types: dict[str, pa.DataType] | None = None, drop: tuple[str, ...] = (),
            meta: Callable[[dict[str, Any]], Any] | None = None, raw_meta: bytes | None = None,
            no_meta: bool = False) -> Path:
    """Copy a trace with one flaw: edited cells, a column of another type, a dropped
    column, or other metadata (edited JSON, raw bytes, or none)."""
    t = pq.read_table(src)
    cols = {n: t.column(n).to_numpy().copy() for n in t.column_names}
    if edit is not None:
        edit(cols)
    types = types or {}
    fields, arrays = [], []
    for f in t.schema:
        if f.name in drop:
            continue
        typ = types.get(f.name, f.type)
        data = cols[f.name]
        arrays.append(pa.array([str(x) for x in data] if typ == pa.string() else data, type=typ))
        fields.append(pa.field(f.name, typ))
    m: dict[bytes, bytes] = {}
    if raw_meta is not None:
        m[META_KEY] = raw_meta
    elif not no_meta:
        doc = read_meta(src)
        m[META_KEY] = json.dumps(meta(doc) if meta is not None else doc).encode()
    pq.write_table(pa.Table.from_arrays(arrays, schema=pa.schema(fields, metadata=m)), dst)
    return dst


def set_cell(col: str, row: int, value: float) -> Callable[[Table], None]:
    def edit(cols: Table) -> None:
        cols[col][row] = value
    return edit


def time_back(row: int) -> Callable[[Table], None]:
    def edit(cols: Table) -> None:
        cols["t_s"][row] = cols["t_s"][row - 1] - DT
    return edit


def meta_set(key: str, value: Any, sub: str | None = None) -> Callable[[dict[str, Any]], Any]:
    def f(doc: dict[str, Any]) -> dict[str, Any]:
        if sub is None:
            doc[key] = value
        else:
            doc[sub][key] = value
        return doc
    return f


def meta_del(key: str) -> Callable[[dict[str, Any]], Any]:
    def f(doc: dict[str, Any]) -> dict[str, Any]:
        del doc[key]
        return doc
    return f


@dataclass(frozen=True)
class Bad:
    id: str
    make: Callable[[Path, Path], Path]  # (clean trace, destination) -> bad trace
    field: str | None  # what the error must name after the file (None: the file only)
    problem: str  # a word of the message


def _truncated(src: Path, dst: Path) -> Path:
    raw = src.read_bytes()
    dst.write_bytes(raw[: len(raw) // 2])
    return dst


def _text(src: Path, dst: Path) -> Path:
    dst.write_text("step,t_s,gap_m\n0,0.0,50.0\n", encoding="utf-8")
    return dst


def _empty(src: Path, dst: Path) -> Path:
    dst.write_bytes(b"")
    return dst


def _nonexistent(src: Path, dst: Path) -> Path:
    return dst.parent / "does_not_exist.parquet"


def _directory(src: Path, dst: Path) -> Path:
    d = dst.parent / "a_directory.parquet"
    d.mkdir()
    return d


def r(**kw: Any) -> Callable[[Path, Path], Path]:
    return lambda src, dst: rewrite(src, dst, **kw)


BAD = [
    Bad("truncated", _truncated, None, "Parquet"),
    Bad("not_parquet", _text, None, "Parquet"),
    Bad("empty_file", _empty, None, "Parquet"),
    Bad("nonexistent", _nonexistent, None, "no such file"),
    Bad("directory", _directory, None, "Parquet"),
    Bad("missing_column", r(drop=("brake",)), "column brake", "missing"),
    Bad("missing_cage_column", r(drop=("cage_TTC",)), "column cage_TTC", "missing"),
    Bad("float32_column", r(types={"gap_m": pa.float32()}), "column gap_m", "wrong type"),
    Bad("string_column", r(types={"v_host_mps": pa.string()}), "column v_host_mps", "wrong type"),
    Bad("int_bool_column", r(types={"intervened": pa.int8()}), "column intervened", "wrong type"),
    Bad("float_step", r(types={"step": pa.float64()}), "column step", "wrong type"),
    Bad("nan_gap", r(edit=set_cell("gap_m", 123, math.nan)), "column gap_m, row 123", "NaN"),
    Bad("nan_lead_speed", r(edit=set_cell("v_lead_mps", 1777, math.nan)), "column v_lead_mps, row 1777", "NaN"),
    Bad("nan_t", r(edit=set_cell("t_s", 9, math.nan)), "column t_s, row 9", "NaN"),
    Bad("time_backwards", r(edit=time_back(321)), "column t_s, row 321", "backwards"),
    Bad("time_backwards_late", r(edit=time_back(2345)), "column t_s, row 2345", "backwards"),
    Bad("no_metadata", r(no_meta=True), "metadata.spec.toml", "spec"),
    Bad("metadata_not_json", r(raw_meta=b"{not json"), "metadata", "metadata"),
    Bad("missing_dt", r(meta=meta_del("dt_s")), "metadata.dt_s", "positive"),
    Bad("zero_dt", r(meta=meta_set("dt_s", 0)), "metadata.dt_s", "positive"),
    Bad("negative_dt", r(meta=meta_set("dt_s", -0.04)), "metadata.dt_s", "positive"),
    Bad("string_dt", r(meta=meta_set("dt_s", "0.04")), "metadata.dt_s", "positive"),
    Bad("null_dt", r(meta=meta_set("dt_s", None)), "metadata.dt_s", "positive"),
    Bad("nan_dt", r(meta=meta_set("dt_s", math.nan)), "metadata.dt_s", "positive"),
    Bad("spec_hash_mismatch", r(meta=meta_set("sha256", "0" * 64, sub="spec")), "metadata.spec.sha256", "SHA-256"),
    Bad("spec_not_toml", r(meta=lambda d: {**d, "spec": {"name": "x", "toml": "name = ",
                                                      "sha256": hashlib.sha256(b"name = ").hexdigest()}}),
        "metadata.spec.toml", "TOML"),
    Bad("vehicle_not_a_number", r(meta=meta_set("mass_kg", "heavy", sub="vehicle")), "metadata.vehicle", "vehicle"),
    Bad("vehicle_negative", r(meta=meta_set("mass_kg", "-1500", sub="vehicle")), "metadata.vehicle", "vehicle"),
    Bad("vehicle_unknown_key", r(meta=meta_set("colour", "red", sub="vehicle")), "metadata.vehicle", "vehicle"),
    # --- the cases below are not caught by cageverify (see the report) ---
    # a JSON boolean is not a number (Python's bool is an int subclass: dt = 1.0 s)
    Bad("bool_dt", r(meta=meta_set("dt_s", True)), "metadata.dt_s", "positive"),
    # an infinite sampling period (JSON Infinity) is no sampling period
    Bad("infinite_dt", r(meta=meta_set("dt_s", math.inf)), "metadata.dt_s", "positive"),
    # valid JSON that is not an object: AttributeError escapes
    Bad("metadata_not_object", r(raw_meta=b"[1, 2]"), "metadata", "metadata"),
    # JSON Infinity as a vehicle parameter: Fraction(inf) raises OverflowError, not caught
    Bad("vehicle_infinite", r(meta=meta_set("mass_kg", math.inf, sub="vehicle")), "metadata.vehicle", "vehicle"),
    # the vehicle entry not an object: AttributeError escapes
    Bad("vehicle_not_object", r(meta=meta_set("vehicle", "sedan")), "metadata.vehicle", "vehicle"),
    # a final_state entry that is not a number: ValueError escapes
    Bad("final_state_not_a_number", r(meta=meta_set("gap_m", "far", sub="final_state")),
        "metadata.final_state", "final"),
]


@pytest.mark.parametrize("case", BAD, ids=[b.id for b in BAD])
def test_bad_trace_raises_trace_error(case: Bad, clean: Path, tmp_path: Path) -> None:
    """audit() raises TraceError (an InputError) naming the file and the field/column/row."""
    path = case.make(clean, tmp_path / f"{case.id}.parquet")
    with pytest.raises(TraceError) as info:
        audit(path)
    err = info.value
    assert isinstance(err, InputError)
    assert err.source == str(path)
    line = str(err)
    assert "\n" not in line
    if case.field is None:
        assert err.field is None
    else:
        assert err.field is not None and err.field.startswith(case.field), line
    assert case.problem.lower() in line.lower()


def test_no_metadata_audits_with_explicit_spec(clean: Path, tmp_path: Path) -> None:
    """Without the embedded spec, --spec supplies it (but dt_s is still needed)."""
    path = rewrite(clean, tmp_path / "nospec.parquet", meta=meta_del("spec"))
    with pytest.raises(TraceError, match="pass --spec"):
        audit(path)
    assert audit(path, resolve(None)).clean
    bare = rewrite(clean, tmp_path / "bare.parquet", no_meta=True)
    with pytest.raises(TraceError, match="dt_s"):
        audit(bare, resolve(None))


CLI_CASES = ["truncated", "not_parquet", "nonexistent", "missing_column", "float32_column", "string_column",
             "nan_gap", "time_backwards", "missing_dt",
             # not caught today: a traceback and exit 1 ("violations found") instead of exit 2
             "metadata_not_object", "vehicle_infinite"]


@pytest.mark.parametrize("case_id", CLI_CASES)
def test_cli_audit_bad_trace(case_id: str, clean: Path, tmp_path: Path) -> None:
    """`cageverify audit BAD`: exit 2, exactly one stderr line naming the file, no traceback,
    nothing on stdout."""
    case = next(b for b in BAD if b.id == case_id)
    path = case.make(clean, tmp_path / f"{case.id}.parquet")
    proc = run_cli("audit", path)
    assert "Traceback" not in proc.stderr, proc.stderr[-2000:]
    assert proc.returncode == 2, proc.stdout + proc.stderr
    lines = stderr_lines(proc)
    assert len(lines) == 1, proc.stderr
    assert str(path) in lines[0]
    if case.field is not None:
        assert case.field in lines[0]
    assert proc.stdout == ""


def test_cli_bad_trace_among_good_ones(clean: Path, tmp_path: Path) -> None:
    """One bad file among clean ones: still an input error (exit 2), naming the bad one."""
    bad = rewrite(clean, tmp_path / "bad.parquet", drop=("throttle",))
    proc = run_cli("audit", clean, bad, "--json")
    assert proc.returncode == 2
    lines = stderr_lines(proc)
    assert len(lines) == 1 and str(bad) in lines[0] and "column throttle" in lines[0]


# ---------------------------------------------------------------- chunked reading


def _violations(rep: Any) -> list[tuple[str, int, float]]:
    return sorted((v.check, v.step, v.t_s) for v in rep.violations)


def _same_summary(a: dict[str, Any], b: dict[str, Any]) -> None:
    assert a.keys() == b.keys()
    for k in a:
        if isinstance(a[k], float) and k.startswith("mean"):
            assert a[k] == pytest.approx(b[k], rel=1e-12, abs=1e-12), k  # sums in another order
        else:
            assert a[k] == b[k], k


@pytest.mark.parametrize("chunk", [1000, 7, 2499, 2500, 4096])
def test_chunked_audit_equals_default(chunk: int, clean: Path, tmp_path: Path) -> None:
    """The same counts, violations and summary whatever the chunk size, on a clean trace
    and on one with defects scattered across chunks."""
    def scatter(cols: Table) -> None:
        cols["collision"][[3, 999, 1000, 2400]] = True
        cols["a_host_mps2"][[1500, 2001]] += 0.01
        cols["th_s"][[0, 1999, 2499]] *= 1.5

    dirty = rewrite(clean, tmp_path / "dirty.parquet", edit=scatter)
    for path in (clean, dirty):
        whole, parts = audit(path), audit(path, chunk_rows=chunk)
        assert parts.rows == whole.rows == 2500
        assert parts.counts == whole.counts
        assert _violations(parts) == _violations(whole)
        _same_summary(parts.summary, whole.summary)
    assert audit(dirty).counts == {**dict.fromkeys(CHECKS, 0), "collision": 4, "kinematics.host_speed": 2,
                                   "log.th": 3}


def _host_speed(row: int) -> tuple[Callable[[Table], None], dict[str, list[int]]]:
    return set_cell_add("a_host_mps2", row, 0.01), {"kinematics.host_speed": [row]}


def _lead_speed(row: int) -> tuple[Callable[[Table], None], dict[str, list[int]]]:
    return set_cell_add("a_lead_mps2", row, 0.01), {"kinematics.lead_speed": [row + 1]}


def _dt(row: int) -> tuple[Callable[[Table], None], dict[str, list[int]]]:
    def edit(cols: Table) -> None:
        cols["t_s"][row:] += DT / 2
    return edit, {"kinematics.dt": [row]}


def _gap(row: int) -> tuple[Callable[[Table], None], dict[str, list[int]]]:
    def edit(cols: Table) -> None:
        cols["gap_m"][row] += 1e-3  # logs not recomputed: also log.th / log.ttc / log.cage_demand at row
    return edit, {"kinematics.gap": [row, row + 1]}


def set_cell_add(col: str, row: int, delta: float) -> Callable[[Table], None]:
    def edit(cols: Table) -> None:
        cols[col][row] += delta
    return edit


@pytest.mark.parametrize("row", [999, 1000, 1001])
@pytest.mark.parametrize("kind", [_host_speed, _lead_speed, _dt, _gap], ids=["host_speed", "lead_speed", "dt", "gap"])
def test_defect_at_chunk_boundary_found_once(kind: Callable[[int], tuple[Callable[[Table], None],
                                                                          dict[str, list[int]]]],
                                             row: int, clean: Path, tmp_path: Path) -> None:
    """A between-steps defect on either side of the boundary of 1000-row chunks is found
    exactly once, at its step, as without chunks."""
    edit, want = kind(row)
    path = rewrite(clean, tmp_path / "b.parquet", edit=edit)
    for chunk in (1000, 1 << 20):
        rep = audit(path, chunk_rows=chunk)
        got: dict[str, list[int]] = {}
        for v in rep.violations:
            if v.check.startswith("kinematics."):
                got.setdefault(v.check, []).append(v.step)
        assert got == want, chunk
