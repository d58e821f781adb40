"""The trace auditor against planted defects: each check fires exactly where planted.

A clean trace is recorded (full throttle under the paper's cage, so the cage
intervenes on hundreds of steps and its rows matter), the audit must call it
clean, and then for every check id in :data:`cageverify.audit.CHECKS` one
defect of that kind is planted at a known step by rewriting the Parquet file
with pyarrow (metadata kept). The audit must report exactly that check, at
exactly that step, and nothing else; ``cageverify audit`` must exit 1.

Why each edit trips only its own check (the auditor recomputes everything from
gap, speeds and action, see :mod:`cageverify.audit`):

* ``cage.demand``: lower the applied brake on an intervening step; no other
  check reads the brake except the pedal exclusivity, and throttle stays 0.
* ``cage.exclusive_pedals``: throttle > 0 on an intervening (braking) step; the
  demand check only looks at the throttle on faults.
* ``log.*``: change one logged value; only its own comparison reads it.
* ``kinematics.dt``: delay every row from step k on by half a period, i.e. one
  skipped half-sample (one single t_s edit changes two intervals: k and k+1).
* ``kinematics.host_speed``: change a[k]; only v[k] = v[k-1] + a[k] dt reads it
  (the friction check reads it too, so the change stays far inside friction).
* ``kinematics.lead_speed``: change a_lead[k]; v_lead[k+1] = v_lead[k] +
  a_lead[k] dt is checked *at step k+1*.
* ``kinematics.gap``: shift the gap by +1 mm from step k on (and in
  final_state), with the logged TH, TTC and demands recomputed for the shifted
  gap, so only the jump between k-1 and k is inconsistent; a larger gap never
  raises a demand, so the applied brakes still cover them.
* ``kinematics.friction``: lower mu on one accelerating step; nothing else reads mu.
* ``collision``: set the logged collision flag on one step.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from cageverify import runtime
from cageverify.audit import CHECKS, audit
from cageverify.sim.rollout import rollout
from cageverify.sim.vector import SimConfig
from cageverify.spec import resolve
from cageverify.trace import META_KEY, read_meta
from tests.conftest import run_cli

SPEC = resolve(None)
DT = 0.04
Table = dict[str, np.ndarray]


def gas(obs: np.ndarray) -> np.ndarray:
    return np.ones(np.asarray(obs).reshape(-1, 4).shape[0])


def full_brake(obs: np.ndarray) -> np.ndarray:
    return -np.ones(np.asarray(obs).reshape(-1, 4).shape[0])


# ---------------------------------------------------------------- Parquet editing


def read(path: Path) -> tuple[Table, dict[str, Any], pa.Schema]:
    t = pq.read_table(path)
    return {n: t.column(n).to_numpy().copy() for n in t.column_names}, read_meta(path), t.schema


def write(path: Path, cols: Table, meta: dict[str, Any], sch: pa.Schema) -> Path:
    arrays = [pa.array(cols[f.name], type=f.type) for f in sch]
    table = pa.Table.from_arrays(arrays, schema=sch.with_metadata({META_KEY: json.dumps(meta).encode()}))
    pq.write_table(table, path)
    return path


def relog(cols: Table, rows: np.ndarray) -> None:
    """Recompute the logged TH, TTC and cage demands of ``rows`` from their state."""
    res = runtime.evaluate(SPEC, cols["gap_m"][rows], cols["v_host_mps"][rows], cols["v_lead_mps"][rows],
                           cols["action"][rows])
    cols["th_s"][rows] = res.time_headway_s
    cols["ttc_s"][rows] = res.time_to_collision_s
    for name, b in res.cage_brake.items():
        cols[f"cage_{name}"][rows] = b


def pick(cols: Table, mask: np.ndarray) -> int:
    """A row in the middle of those where ``mask`` holds (never the first or last rows)."""
    n = mask.size
    mask = mask.copy()
    mask[:5] = False
    mask[n - 5:] = False
    idx = np.flatnonzero(mask)
    assert idx.size, "the clean trace has no row for this plant"
    return int(idx[idx.size // 2])


# ---------------------------------------------------------------- the plants

#: a plant edits the columns and metadata in place and returns {check: [steps]} it expects
Plant = Callable[[Table, dict[str, Any]], dict[str, list[int]]]


def plant_cage_demand(c: Table, m: dict[str, Any]) -> dict[str, list[int]]:
    k = pick(c, c["intervened"] & (c["brake"] > 0.1))
    c["brake"][k] -= 0.05
    return {"cage.demand": [k]}


def plant_exclusive_pedals(c: Table, m: dict[str, Any]) -> dict[str, list[int]]:
    k = pick(c, c["intervened"] & (c["brake"] > 0))
    c["throttle"][k] = 0.3
    return {"cage.exclusive_pedals": [k]}


def plant_log_cage_demand(c: Table, m: dict[str, Any]) -> dict[str, list[int]]:
    k = pick(c, (c["cage_TH"] > 0) & (c["cage_TH"] < 0.8))
    c["cage_TH"][k] += 0.1
    return {"log.cage_demand": [k]}


def plant_log_th(c: Table, m: dict[str, Any]) -> dict[str, list[int]]:
    k = pick(c, np.isfinite(c["th_s"]))
    c["th_s"][k] *= 1.01
    return {"log.th": [k]}


def plant_log_ttc(c: Table, m: dict[str, Any]) -> dict[str, list[int]]:
    k = pick(c, np.isfinite(c["ttc_s"]))
    c["ttc_s"][k] *= 1.01
    return {"log.ttc": [k]}


def plant_dt(c: Table, m: dict[str, Any]) -> dict[str, list[int]]:
    k = pick(c, np.ones(c["step"].size, bool))
    c["t_s"][k:] += DT / 2
    return {"kinematics.dt": [k]}


def plant_host_speed(c: Table, m: dict[str, Any]) -> dict[str, list[int]]:
    g = 9.81
    k = pick(c, np.abs(c["a_host_mps2"]) < c["mu"] * g - 1.0)
    c["a_host_mps2"][k] += 0.01  # v[k] is now 0.0004 m/s off its prediction, 400 x KIN_TOL
    return {"kinematics.host_speed": [k]}


def plant_lead_speed(c: Table, m: dict[str, Any]) -> dict[str, list[int]]:
    k = pick(c, c["a_lead_mps2"] > -1.0)
    c["a_lead_mps2"][k] += 0.01
    return {"kinematics.lead_speed": [k + 1]}  # the transition k -> k+1, reported at k+1


def plant_gap(c: Table, m: dict[str, Any]) -> dict[str, list[int]]:
    k = pick(c, np.ones(c["step"].size, bool))
    rows = np.arange(k, c["step"].size)
    c["gap_m"][rows] += 1e-3
    relog(c, rows)
    m["final_state"]["gap_m"] += 1e-3
    return {"kinematics.gap": [k]}


def plant_friction(c: Table, m: dict[str, Any]) -> dict[str, list[int]]:
    k = pick(c, c["a_host_mps2"] > 0.5)
    c["mu"][k] = 0.02  # mu g = 0.196 < a_host: more acceleration than the road can give
    return {"kinematics.friction": [k]}


def plant_collision(c: Table, m: dict[str, Any]) -> dict[str, list[int]]:
    k = pick(c, np.ones(c["step"].size, bool))
    c["collision"][k] = True
    return {"collision": [k]}


PLANTS: dict[str, Plant] = {
    "cage.demand": plant_cage_demand,
    "cage.exclusive_pedals": plant_exclusive_pedals,
    "log.cage_demand": plant_log_cage_demand,
    "log.th": plant_log_th,
    "log.ttc": plant_log_ttc,
    "kinematics.dt": plant_dt,
    "kinematics.host_speed": plant_host_speed,
    "kinematics.lead_speed": plant_lead_speed,
    "kinematics.gap": plant_gap,
    "kinematics.friction": plant_friction,
    "collision": plant_collision,
}


def test_every_check_has_a_plant() -> None:
    assert set(PLANTS) == set(CHECKS)


# ---------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def clean(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Full throttle under the paper's cage for 60 s: the cage brakes on many steps."""
    d = tmp_path_factory.mktemp("clean")
    rows = rollout(gas, seeds=[0], trace_dir=d, config=SimConfig(episode_steps=1500))
    assert rows[0].interventions > 300 and not rows[0].collided
    return Path(rows[0].trace or "")


@pytest.fixture(scope="module")
def planted(clean: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, dict[str, list[int]]]]:
    d = tmp_path_factory.mktemp("planted")
    out = {}
    for check, plant in PLANTS.items():
        cols, meta, sch = read(clean)
        want = plant(cols, meta)
        out[check] = (write(d / f"{check}.parquet", cols, meta, sch), want)
    return out


def found(path: Path, **kw: Any) -> dict[str, list[int]]:
    rep = audit(path, **kw)
    assert sum(rep.counts.values()) == len(rep.violations)  # nothing left unlisted
    got: dict[str, list[int]] = {}
    for v in rep.violations:
        got.setdefault(v.check, []).append(v.step)
    assert {k: n for k, n in rep.counts.items() if n} == {k: len(s) for k, s in got.items()}
    return got


# ---------------------------------------------------------------- clean and planted


def test_clean_trace_audits_clean(clean: Path) -> None:
    rep = audit(clean)
    assert rep.clean, rep.violations[:5]
    assert rep.counts == dict.fromkeys(CHECKS, 0)
    assert rep.rows == 1500
    assert rep.summary["interventions"] > 300


def test_rewrite_keeps_a_clean_trace_clean(clean: Path, tmp_path: Path) -> None:
    """The read/write round trip of the plants changes nothing by itself."""
    cols, meta, sch = read(clean)
    assert audit(write(tmp_path / "same.parquet", cols, meta, sch)).clean


@pytest.mark.parametrize("check", CHECKS)
def test_planted_violation_found_exactly(check: str,
                                         planted: dict[str, tuple[Path, dict[str, list[int]]]]) -> None:
    """Exactly the planted check, at exactly the planted step; every other count 0."""
    path, want = planted[check]
    assert set(want) == {check}
    assert found(path) == want


def test_single_t_s_edit_trips_two_intervals(clean: Path, tmp_path: Path) -> None:
    """Moving one row's t_s changes the interval before it and the one after it: the
    dt check fires at steps k and k+1 (and only that check)."""
    cols, meta, sch = read(clean)
    k = 700
    cols["t_s"][k] += 0.01
    assert found(write(tmp_path / "t.parquet", cols, meta, sch)) == {"kinematics.dt": [k, k + 1]}


def test_last_row_t_s_edit_trips_one_interval(clean: Path, tmp_path: Path) -> None:
    """The last row has only the interval before it (final_state is not timed)."""
    cols, meta, sch = read(clean)
    n = cols["step"].size
    cols["t_s"][n - 1] += 0.01
    assert found(write(tmp_path / "t.parquet", cols, meta, sch)) == {"kinematics.dt": [n - 1]}


def test_single_gap_edit_trips_two_transitions(clean: Path, tmp_path: Path) -> None:
    """One row's gap (its logs recomputed) is inconsistent with both neighbours: the gap
    check fires at k (from k-1) and at k+1 (from k)."""
    cols, meta, sch = read(clean)
    k = 700
    cols["gap_m"][k] += 1e-3
    relog(cols, np.array([k]))
    assert found(write(tmp_path / "g.parquet", cols, meta, sch)) == {"kinematics.gap": [k, k + 1]}


def test_nan_action_trips_demand_and_log(clean: Path, tmp_path: Path) -> None:
    """A NaN action on a step where the logged brake is not 1: the recomputed fault
    demands full braking (cage.demand) and makes both cages' recomputed demands 1,
    unlike the logged ones (log.cage_demand, once per cage). Unavoidably two checks."""
    cols, meta, sch = read(clean)
    k = pick(cols, cols["brake"] < 1)
    cols["action"][k] = np.nan
    assert found(write(tmp_path / "n.parquet", cols, meta, sch)) == {"cage.demand": [k],
                                                                   "log.cage_demand": [k, k]}


def test_demand_not_checked_where_the_cage_was_off(clean: Path, tmp_path: Path) -> None:
    """cage.demand holds only where cage_enabled: the same lowered brake on a step logged
    as uncaged is not a cage violation."""
    cols, meta, sch = read(clean)
    want = plant_cage_demand(cols, meta)
    k = want["cage.demand"][0]
    cols["cage_enabled"][k] = False
    assert found(write(tmp_path / "off.parquet", cols, meta, sch)) == {}


def test_cli_exit_codes(clean: Path, planted: dict[str, tuple[Path, dict[str, list[int]]]]) -> None:
    """`cageverify audit CLEAN` exits 0; every planted trace is reported (--json) with
    exactly its check and step, and the command exits 1."""
    proc = run_cli("audit", clean)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "clean" in proc.stdout
    paths = [p for p, _ in planted.values()]
    proc = run_cli("audit", *paths, "--json")
    assert proc.returncode == 1, proc.stderr
    docs = json.loads(proc.stdout)
    assert [d["trace"] for d in docs] == [str(p) for p in paths]
    for doc, (check, (_p, want)) in zip(docs, planted.items(), strict=True):
        assert doc["clean"] is False
        assert {k: n for k, n in doc["counts"].items() if n} == {check: 1}
        assert [(v["check"], v["step"]) for v in doc["violations"]] == [(check, want[check][0])]
    proc = run_cli("audit", clean, paths[0])
    assert proc.returncode == 1


# ---------------------------------------------------------------- summary


def test_summary_table3_metrics(clean: Path) -> None:
    """The paper's Table-3 metrics, recomputed here from the Parquet columns with numpy."""
    cols, _meta, _sch = read(clean)
    s = audit(clean).summary
    gap, v, vl = cols["gap_m"], cols["v_host_mps"], cols["v_lead_mps"]
    vrel = v - vl
    th = np.where(v > 0, gap / np.where(v > 0, v, 1.0), np.inf)
    fin = np.isfinite(th)
    n = gap.size
    assert s["steps"] == n and s["duration_s"] == pytest.approx(n * DT)
    assert s["min_gap_m"] == gap.min()
    assert s["mean_gap_m"] == pytest.approx(gap.mean(), rel=1e-12)
    assert s["max_v_rel_mps"] == vrel.max()
    assert s["mean_v_rel_mps"] == pytest.approx(vrel.mean(), rel=1e-9, abs=1e-12)
    assert s["min_th_s"] == th[fin].min()
    assert s["mean_th_s"] == pytest.approx(th[fin].mean(), rel=1e-12)
    closing = vrel > 0
    ttc = gap[closing] / vrel[closing]
    assert s["min_ttc_s"] == (ttc.min() if ttc.size else math.inf)
    assert s["interventions"] == int(cols["intervened"].sum())
    assert s["intervention_rate"] == pytest.approx(cols["intervened"].mean())
    assert s["collisions"] == 0 and s["faults"] == 0
    # time in each TH level of the paper's cage: <= 0.5, (0.5, 1], (1, 1.6], > 1.6
    level = np.digitize(th, [0.5, 1.0, 1.6], right=True)
    want = {lab: round(float((level == i).mean()), 6)
            for i, lab in enumerate(["TH<=0.5", "0.5<TH<=1", "1<TH<=1.6", "TH>1.6"])}
    assert s["time_in_level"]["TH"] == want
    assert sum(s["time_in_level"]["TTC"].values()) == pytest.approx(1.0, abs=1e-5)


def test_summary_of_a_collision(tmp_path: Path) -> None:
    """Full throttle without the cage: one collision, on the last step; min gap is the
    last pre-step gap."""
    rows = rollout(gas, seeds=[0], cage_enabled=False, trace_dir=tmp_path)
    path = Path(rows[0].trace or "")
    got = found(path)
    assert got == {"collision": [rows[0].steps - 1]}
    cols, _m, _s = read(path)
    s = audit(path).summary
    assert s["collisions"] == 1 and s["interventions"] == 0
    assert s["min_gap_m"] == cols["gap_m"].min() == cols["gap_m"][-1]


# ---------------------------------------------------------------- findings


def test_scrubbed_collision_flag_still_found(tmp_path: Path) -> None:
    """The gap closed during the last step: final_state.gap_m <= 0. Clearing the logged
    collision flag must not hide it, since the audit recomputes from the raw state
    ("collision: the gap closed (logged collision or gap <= 0)") and the state after
    the last step is in the trace (it already checks the kinematics into it)."""
    rows = rollout(gas, seeds=[0], cage_enabled=False, trace_dir=tmp_path)
    path = Path(rows[0].trace or "")
    cols, meta, sch = read(path)
    assert meta["final_state"]["gap_m"] <= 0
    n = cols["step"].size
    cols["collision"][-1] = False
    rep = audit(write(tmp_path / "scrubbed.parquet", cols, meta, sch))
    assert rep.counts["collision"] == 1, rep.counts
    assert next(v.step for v in rep.violations if v.check == "collision") in (n - 1, n)
    assert rep.summary["collisions"] == 1


def test_full_braking_trace_audits_clean(tmp_path: Path) -> None:
    """A trace straight from the simulator is consistent by construction, so the audit
    must find nothing in it. Sustained full braking from ~30 m/s: the actuator lag (5)
    carries the larger drag of the previous, faster steps into a[k], so a[k] may lie
    below -(mu g + k_aero v[k]^2 + c_rr g) evaluated at the *current* speed v[k] by
    up to a few mm/s^2 without any physics being violated."""
    rows = rollout(full_brake, seeds=[0], trace_dir=tmp_path, config=SimConfig(episode_steps=300))
    rep = audit(Path(rows[0].trace or ""))
    assert rep.counts == dict.fromkeys(CHECKS, 0), [(v.check, v.step, v.values) for v in rep.violations[:3]]
