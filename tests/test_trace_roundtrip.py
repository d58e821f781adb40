"""Parquet traces: what rollout writes is the episode, complete, in order, with provenance.

Each trace is read back with pyarrow and compared with the documented schema
(:mod:`cageverify.trace`), with the metadata rollout promises, and row by row
with the same episode re-simulated by hand through :class:`VectorFollowing`.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from cageverify.sim.dynamics import VehicleParams
from cageverify.sim.policies import IDMPolicy
from cageverify.sim.rollout import CHUNK, policy_fingerprint, rollout
from cageverify.sim.scenario import Scenario
from cageverify.sim.vector import SimConfig, VectorFollowing
from cageverify.spec import resolve
from cageverify.trace import META_KEY, TraceWriter, read_meta, schema

SPEC = resolve(None)
DT = 0.04

#: the documented columns and their Arrow types, in order
COLUMNS: list[tuple[str, pa.DataType]] = [
    ("step", pa.int64()), ("t_s", pa.float64()), ("gap_m", pa.float64()), ("v_host_mps", pa.float64()),
    ("v_lead_mps", pa.float64()), ("a_host_mps2", pa.float64()), ("a_lead_mps2", pa.float64()),
    ("mu", pa.float64()), ("th_s", pa.float64()), ("ttc_s", pa.float64()), ("action", pa.float64()),
    ("throttle", pa.float64()), ("brake", pa.float64()), ("cage_TH", pa.float64()), ("cage_TTC", pa.float64()),
    ("intervened", pa.bool_()), ("fault", pa.bool_()), ("cage_enabled", pa.bool_()), ("collision", pa.bool_()),
]

#: trace column -> the VectorFollowing info key holding it
INFO_KEY = {"gap_m": "pre:gap_m", "v_host_mps": "pre:v_host_mps", "v_lead_mps": "pre:v_lead_mps",
            "a_host_mps2": "pre:a_host_mps2", "a_lead_mps2": "a_lead_mps2", "mu": "mu", "th_s": "th_s",
            "ttc_s": "ttc_s", "action": "action", "throttle": "throttle", "brake": "brake",
            "cage_TH": "cage:TH", "cage_TTC": "cage:TTC", "intervened": "intervened", "fault": "fault",
            "cage_enabled": "cage_enabled", "collision": "collision"}


def resimulate(seed: int, policy: Any) -> tuple[dict[str, np.ndarray], dict[str, float]]:
    """The episode by hand: every step's info, and the state after the last step."""
    vec = VectorFollowing(1)
    obs = vec.reset([seed])
    rows: dict[str, list[Any]] = {k: [] for k in INFO_KEY}
    while not vec.done[0]:
        obs, _r, _t, _tr, info = vec.step(policy(obs))
        for col, key in INFO_KEY.items():
            rows[col].append(info[key][0])
    final = {"gap_m": float(vec.gap[0]), "v_host_mps": float(vec.v[0]), "a_host_mps2": float(vec.a[0]),
             "v_lead_mps": float(vec.v_lead[0])}
    return {k: np.array(v) for k, v in rows.items()}, final


@pytest.fixture(scope="module")
def long_trace(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[Any]]:
    """IDM under the cage, one naturalistic 5-minute episode (7500 steps > CHUNK = 4096)."""
    d = tmp_path_factory.mktemp("long")
    rows = rollout(IDMPolicy(), seeds=[7], trace_dir=d)
    return d, rows


def test_one_file_per_episode(tmp_path: Path) -> None:
    rows = rollout(IDMPolicy(), seeds=[3, 4, 5], trace_dir=tmp_path, config=SimConfig(episode_steps=50))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["seed3.parquet", "seed4.parquet", "seed5.parquet"]
    assert [r.trace for r in rows] == [str(tmp_path / f"seed{s}.parquet") for s in (3, 4, 5)]


def test_schema_is_documented(long_trace: tuple[Path, list[Any]]) -> None:
    """Exactly the documented columns, in order, with their types (and schema() agrees)."""
    _d, rows = long_trace
    sch = pq.read_schema(rows[0].trace)
    assert [(f.name, f.type) for f in sch] == COLUMNS
    assert [(f.name, f.type) for f in schema(["TH", "TTC"])] == COLUMNS


def test_rows_complete_and_ordered(long_trace: tuple[Path, list[Any]]) -> None:
    """A 7500-step episode, longer than rollout's 4096-row buffer: every step is there,
    once, in order, at t = k * dt."""
    _d, rows = long_trace
    assert rows[0].steps == 7500 > CHUNK
    t = pq.read_table(rows[0].trace)
    assert t.num_rows == 7500
    step = t.column("step").to_numpy()
    np.testing.assert_array_equal(step, np.arange(7500))
    np.testing.assert_array_equal(t.column("t_s").to_numpy(), np.arange(7500) * DT)


def test_rows_equal_the_episode(long_trace: tuple[Path, list[Any]]) -> None:
    """Every cell equals the re-simulated episode bit for bit (so the rows were not
    shifted, duplicated or mixed up across the buffer boundary); final_state is the
    state after the last step."""
    _d, rows = long_trace
    t = pq.read_table(rows[0].trace)
    want, final = resimulate(7, IDMPolicy())
    for col in INFO_KEY:
        got = t.column(col).to_numpy()
        assert np.array_equal(got, want[col], equal_nan=True), col
    meta = read_meta(rows[0].trace)
    for k, v in final.items():
        assert meta["final_state"][k] == v, k
    assert meta["final_state"]["steps"] == 7500
    assert meta["final_state"]["collided"] is False


def test_metadata(long_trace: tuple[Path, list[Any]]) -> None:
    """Spec name, SHA-256 and TOML (the TOML hashing to the SHA-256), policy name and
    SHA-256, seed, dt_s, vehicle parameters, cage flag, rows, final state."""
    _d, rows = long_trace
    meta = read_meta(rows[0].trace)
    spec_text = (Path(SPEC.source)).read_text(encoding="utf-8")
    assert meta["spec"] == {"name": "kuutti2021", "sha256": SPEC.sha256, "toml": spec_text}
    assert hashlib.sha256(meta["spec"]["toml"].encode()).hexdigest() == SPEC.sha256
    name, sha = policy_fingerprint(IDMPolicy())
    assert meta["policy"] == {"name": "IDMPolicy", "sha256": sha}
    assert name == "IDMPolicy" and len(sha) == 64
    assert meta["seed"] == 7
    assert meta["scenario"] is None
    assert meta["dt_s"] == DT
    assert meta["cage_enabled"] is True
    assert meta["vehicle"] == VehicleParams().to_json()
    assert VehicleParams(**meta["vehicle"]) == VehicleParams()
    assert meta["rows"] == 7500
    assert set(meta["final_state"]) == {"gap_m", "v_host_mps", "a_host_mps2", "v_lead_mps", "steps", "collided"}
    # the raw key-value metadata is JSON under the documented key
    raw = pq.read_metadata(rows[0].trace).metadata[META_KEY]
    assert json.loads(raw) == meta


def test_policy_fingerprint_tracks_parameters() -> None:
    """Another IDM tuning is another policy: a different SHA-256, the same name."""
    from cageverify.sim.policies import IDMParams

    a = policy_fingerprint(IDMPolicy())
    b = policy_fingerprint(IDMPolicy(IDMParams(time_headway_s=1.5)))
    assert a[0] == b[0] == "IDMPolicy"
    assert a[1] != b[1]
    assert policy_fingerprint(IDMPolicy()) == a


def _scenario(name: str, steps: int) -> Scenario:
    return Scenario(name=name, description="", duration_s=steps * DT, friction=0.9, gap_m=60.0,
                    v_host_mps=25.0, v_lead_mps=25.0, a_host_mps2=0.0, profile="acceleration",
                    times_s=(0.0, 30.0), values=(0.0, -1.0))


def test_episode_lengths_around_the_buffer(tmp_path: Path) -> None:
    """Episodes of 1, CHUNK - 1, CHUNK, CHUNK + 1 and 2 CHUNK + 1 steps in one batch: each
    trace holds exactly its steps 0..n-1, its scenario in the metadata."""
    lengths = [1, CHUNK - 1, CHUNK, CHUNK + 1, 2 * CHUNK + 1]
    scens = [_scenario(f"len{n}", n) for n in lengths]
    assert [s.steps(DT) for s in scens] == lengths
    rows = rollout(IDMPolicy(), scenarios=scens, trace_dir=tmp_path)
    for n, r, s in zip(lengths, rows, scens, strict=True):
        assert r.steps == n and not r.collided
        t = pq.read_table(r.trace)
        np.testing.assert_array_equal(t.column("step").to_numpy(), np.arange(n))
        meta = read_meta(str(r.trace))
        assert meta["rows"] == n == meta["final_state"]["steps"]
        assert meta["seed"] is None
        assert meta["scenario"]["name"] == s.name
        assert meta["scenario"]["toml"] == s.to_toml()
        # consecutive rows chain: row k+1's pre-step speed is row k's speed after the step
        v = t.column("v_host_mps").to_numpy()
        a = t.column("a_host_mps2").to_numpy()
        np.testing.assert_allclose(v[1:], np.maximum(v[:-1] + a[1:] * DT, 0), atol=1e-9)


def test_collided_episode_ends_at_the_collision(tmp_path: Path) -> None:
    """Full throttle without the cage: each trace stops at the colliding step (logged
    collision on the last row only) and final_state has the closed gap."""
    def gas(obs: np.ndarray) -> np.ndarray:
        return np.ones(np.asarray(obs).reshape(-1, 4).shape[0])

    rows = rollout(gas, seeds=[0, 1, 2], cage_enabled=False, trace_dir=tmp_path)
    assert len({r.steps for r in rows}) == 3
    for r in rows:
        assert r.collided
        t = pq.read_table(r.trace)
        assert t.num_rows == r.steps
        col = t.column("collision").to_numpy()
        assert col[-1] and not col[:-1].any()
        assert not t.column("cage_enabled").to_numpy().any()
        meta = read_meta(str(r.trace))
        assert meta["final_state"]["collided"] is True
        assert meta["final_state"]["gap_m"] <= 0
        assert meta["cage_enabled"] is False


# ---------------------------------------------------------------- atomic writes


def test_rollout_leaves_no_temp_files(long_trace: tuple[Path, list[Any]]) -> None:
    d, _rows = long_trace
    assert [p.name for p in d.iterdir()] == ["seed7.parquet"]


def test_exception_inside_writer_leaves_no_file(tmp_path: Path) -> None:
    """An exception inside ``with TraceWriter(...)`` leaves neither the trace nor its
    temporary file; the exception propagates."""
    path = tmp_path / "t.parquet"
    cols = _batch(10)
    with pytest.raises(ZeroDivisionError), TraceWriter(path, ["TH", "TTC"], {"dt_s": DT}) as w:
        w.append(cols)
        w.append(cols)
        _ = 1 / 0
    assert not path.exists()
    assert list(tmp_path.iterdir()) == []


def test_trace_invisible_until_closed(tmp_path: Path) -> None:
    """While writing, only a temporary file exists, never the final name."""
    path = tmp_path / "t.parquet"
    w = TraceWriter(path, ["TH", "TTC"], {"dt_s": DT}, row_group_rows=4)
    w.append(_batch(10))
    assert not path.exists()
    assert len(list(tmp_path.iterdir())) == 1
    assert w.close(final_state={"steps": 10}) == path
    assert [p.name for p in tmp_path.iterdir()] == ["t.parquet"]
    t = pq.read_table(path)
    np.testing.assert_array_equal(t.column("step").to_numpy(), np.arange(10))
    meta = read_meta(path)
    assert meta["rows"] == 10 and meta["dt_s"] == DT and meta["final_state"] == {"steps": 10}
    assert "version" in meta


def test_writer_many_row_groups_in_order(tmp_path: Path) -> None:
    """Batches of uneven sizes across small row groups come back complete and in order."""
    path = tmp_path / "t.parquet"
    with TraceWriter(path, ["TH", "TTC"], {"dt_s": DT}, row_group_rows=7) as w:
        k = 0
        for n in (3, 1, 10, 7, 20, 2):
            w.append(_batch(n, first=k))
            k += n
    md = pq.read_metadata(path)
    assert md.num_rows == k and md.num_row_groups > 1
    np.testing.assert_array_equal(pq.read_table(path).column("step").to_numpy(), np.arange(k))


def test_writer_rejects_bad_batches(tmp_path: Path) -> None:
    w = TraceWriter(tmp_path / "t.parquet", ["TH", "TTC"], {"dt_s": DT})
    cols = _batch(5)
    del cols["cage_TTC"]
    with pytest.raises(KeyError, match="cage_TTC"):
        w.append(cols)
    cols = _batch(5)
    cols["brake"] = np.zeros(4)
    with pytest.raises(ValueError, match="brake"):
        w.append(cols)
    w.abort()
    assert list(tmp_path.iterdir()) == []


def test_failed_rollout_leaves_no_traces(tmp_path: Path) -> None:
    """A policy that raises midway: rollout aborts every trace (none finished yet), the
    directory holds no trace and no temporary file."""
    calls = {"n": 0}
    idm = IDMPolicy()

    def flaky(obs: np.ndarray) -> np.ndarray:
        calls["n"] += 1
        if calls["n"] == 100:
            raise RuntimeError("policy crashed")
        return idm(obs)

    with pytest.raises(RuntimeError, match="policy crashed"):
        rollout(flaky, seeds=[0, 1], trace_dir=tmp_path)
    assert list(tmp_path.iterdir()) == []


def _batch(n: int, first: int = 0) -> dict[str, np.ndarray]:
    cols: dict[str, np.ndarray] = {}
    for name, typ in COLUMNS:
        if typ == pa.bool_():
            cols[name] = np.zeros(n, bool)
        else:
            cols[name] = np.zeros(n)
    cols["step"] = np.arange(first, first + n, dtype=np.int64)
    cols["t_s"] = cols["step"] * DT
    return cols
