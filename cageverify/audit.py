"""`cageverify audit`: check closed-loop traces against the cage invariants.

Everything is recomputed from the raw logged state (gap, speeds, action) with
the runtime, never taken from the logged decisions. Checks (ids):

======================  ======================================================
check                   violated when
======================  ======================================================
cage.demand             cage enabled, and the applied brake is below some
                        cage's demand at that step's state (or a fault was not
                        answered with full braking)
cage.exclusive_pedals   throttle > 0 and brake > 0 on the same step
log.cage_demand         a logged cage demand differs from the recomputed one
log.th, log.ttc         logged TH / TTC disagree with gap and speeds
kinematics.dt           the sampling period is not the trace's ``dt_s`` (or a step is skipped)
kinematics.host_speed   v[k+1] != max(v[k] + a[k+1] dt, 0)
kinematics.lead_speed   v_lead[k+1] != max(v_lead[k] + a_lead[k] dt, 0)
kinematics.gap          gap[k+1] != gap[k] + dt/2 (v_lead[k] + v_lead[k+1] - v[k] - v[k+1])
kinematics.friction     host deceleration beyond mu g plus drag and rolling
                        resistance, host acceleration beyond mu g, or lead
                        deceleration beyond mu g
collision               the gap closed (logged collision or gap <= 0)
======================  ======================================================

Tolerances: the simulator computes in float64, so a consistent trace agrees to
rounding; ``KIN_TOL`` (1e-6 in m, m/s, m/s^2) and ``LOG_RTOL`` (1e-9 relative)
leave room for other simulators' rounding while catching any real defect.

Long traces are read in chunks of ``chunk_rows`` rows (the between-step checks
carry the last row over), so memory stays bounded whatever the trace length.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from cageverify import rules, runtime
from cageverify.errors import InputError
from cageverify.io import check_regular_file
from cageverify.ops import NumpyOps
from cageverify.sim.dynamics import VehicleParams
from cageverify.spec import CageSpec, Metric, SpecError, loads
from cageverify.trace import BOOL_COLUMNS, FLOAT_COLUMNS, MAX_TRACE_BYTES, STATE_COLUMNS, read_meta

KIN_TOL = 1e-6
LOG_RTOL = 1e-9
DEMAND_TOL = 1e-12

CHECKS = ("cage.demand", "cage.exclusive_pedals", "log.cage_demand", "log.th", "log.ttc", "kinematics.dt",
          "kinematics.host_speed", "kinematics.lead_speed", "kinematics.gap", "kinematics.friction", "collision")


class TraceError(InputError):
    """A trace that cannot be read or is malformed (exit code 2)."""


@dataclass(frozen=True)
class Violation:
    check: str
    step: int
    t_s: float
    values: dict[str, float]

    def to_json(self) -> dict[str, Any]:
        return {"check": self.check, "step": self.step, "t_s": self.t_s,
                "values": {k: _json_float(v) for k, v in self.values.items()}}


@dataclass
class AuditReport:
    path: str
    rows: int = 0
    counts: dict[str, int] = field(default_factory=lambda: dict.fromkeys(CHECKS, 0))
    violations: list[Violation] = field(default_factory=list)
    summary: dict[str, Any] = field(default_factory=dict)

    @property
    def clean(self) -> bool:
        return not any(self.counts.values())

    def to_json(self) -> dict[str, Any]:
        return {"trace": self.path, "rows": self.rows, "clean": self.clean, "counts": self.counts,
                "violations": [v.to_json() for v in self.violations], "summary": self.summary}


def _json_float(x: float) -> float | str:
    return x if math.isfinite(x) else str(x)


# ----------------------------------------------------------------- reading


def _open(path: Path) -> pq.ParquetFile:
    try:  # a FIFO would block the Parquet reader, a folder or a dangling link confuse it
        check_regular_file(path, max_bytes=MAX_TRACE_BYTES)
    except InputError as err:
        raise TraceError(err.source, err.field, err.problem) from None
    try:
        return pq.ParquetFile(path)
    except FileNotFoundError:
        raise TraceError(path, None, "no such file") from None
    except (pa.ArrowException, OSError, ValueError) as err:
        raise TraceError(path, None, f"not a readable Parquet file ({_short(err)})") from None


def _short(err: BaseException) -> str:
    return str(err).strip().splitlines()[0][:160] if str(err).strip() else type(err).__name__


def _spec_for(path: Path, meta: dict[str, Any], spec: CageSpec | None) -> CageSpec:
    if spec is not None:
        return spec
    s = meta.get("spec") or {}
    if not isinstance(s, dict):
        raise TraceError(path, "metadata.spec", "must be a JSON object")
    text = s.get("toml")
    if not isinstance(text, str):
        raise TraceError(path, "metadata.spec.toml", "the trace carries no spec: pass --spec")
    if hashlib.sha256(text.encode()).hexdigest() != s.get("sha256"):
        raise TraceError(path, "metadata.spec.sha256", "the embedded spec does not match its SHA-256")
    try:
        return loads(text, f"{path} (embedded spec)", sha256=s.get("sha256"))
    except SpecError as err:
        raise TraceError(path, "metadata.spec.toml", err.line()) from None


def _vehicle(path: Path, meta: dict[str, Any]) -> VehicleParams:
    raw = meta.get("vehicle")
    if raw is None:
        return VehicleParams()
    if not isinstance(raw, dict):
        raise TraceError(path, "metadata.vehicle", "must be a JSON object of parameters")
    try:
        return VehicleParams(**{k: Fraction(v) for k, v in raw.items()})
    except (TypeError, ValueError, ZeroDivisionError, OverflowError) as err:
        raise TraceError(path, "metadata.vehicle", f"bad vehicle parameters ({_short(err)})") from None


def _check_schema(path: Path, pf: pq.ParquetFile, cage_cols: list[str]) -> None:
    sch = pf.schema_arrow
    want: dict[str, tuple[pa.DataType, ...]] = {"step": (pa.int64(), pa.int32())}
    want.update({c: (pa.float64(),) for c in (*FLOAT_COLUMNS, *cage_cols)})
    want.update({c: (pa.bool_(),) for c in BOOL_COLUMNS})
    for name, types in want.items():
        idx = sch.get_field_index(name)
        if idx < 0:
            raise TraceError(path, f"column {name}", "missing")
        if sch.field(idx).type not in types:
            raise TraceError(path, f"column {name}",
                             f"wrong type {sch.field(idx).type} (expected {types[0]})")


# ----------------------------------------------------------------- auditing


class _Acc:
    """Running summary over chunks."""

    def __init__(self, spec: CageSpec) -> None:
        self.n = 0
        self.min_gap = math.inf
        self.sum_gap = 0.0
        self.max_vrel = -math.inf
        self.sum_vrel = 0.0
        self.min_th = math.inf
        self.sum_th = 0.0
        self.n_th = 0
        self.min_ttc = math.inf
        self.interventions = 0
        self.faults = 0
        self.collision = False
        self.levels = {c.name: np.zeros(len(c.segments) + 1, dtype=np.int64) for c in spec.cages}


def audit(path: str | Path, spec: CageSpec | None = None, *, chunk_rows: int = 1 << 20,
          max_reported: int = 20) -> AuditReport:
    """Audit one trace file. Raises :class:`TraceError` on malformed input."""
    path = Path(path)
    pf = _open(path)
    try:
        meta = read_meta(path)
    except InputError as err:
        raise TraceError(err.source, err.field or "metadata", err.problem) from None
    except (ValueError, pa.ArrowException) as err:
        raise TraceError(path, "metadata", f"unreadable cageverify metadata ({_short(err)})") from None
    if not isinstance(meta, dict):
        raise TraceError(path, "metadata", "the cageverify metadata must be a JSON object")
    cages = _spec_for(path, meta, spec)
    cage_cols = [f"cage_{c.name}" for c in cages.cages]
    _check_schema(path, pf, cage_cols)
    dt = meta.get("dt_s")
    if isinstance(dt, bool) or not isinstance(dt, int | float) or not math.isfinite(dt) or not dt > 0:
        raise TraceError(path, "metadata.dt_s", "missing or not a positive finite number")
    dt = float(dt)
    veh = _vehicle(path, meta)
    report = AuditReport(str(path))
    acc = _Acc(cages)
    prev: dict[str, np.ndarray] | None = None
    row0 = 0
    columns = ["step", *FLOAT_COLUMNS, *cage_cols, *BOOL_COLUMNS]
    try:
        batches = pf.iter_batches(batch_size=chunk_rows, columns=columns)
        for batch in batches:
            cols = _columns(path, batch, row0)
            _audit_chunk(path, cages, veh, dt, cols, prev, row0, report, acc, max_reported)
            prev = {k: v[-1:] for k, v in cols.items()}
            row0 += batch.num_rows
    except (pa.ArrowException, OSError) as err:
        raise TraceError(path, None, f"corrupt or truncated Parquet data near row {row0} ({_short(err)})") from None
    final = meta.get("final_state")
    if final is not None and not isinstance(final, dict):
        raise TraceError(path, "metadata.final_state", "must be a JSON object")
    keys = ("gap_m", "v_host_mps", "v_lead_mps", "a_host_mps2")
    if prev is not None and final is not None and set(keys) <= set(final):
        # the transition out of the last row, into the state after the last step
        tail: dict[str, np.ndarray] = {}
        for k in keys:
            v = final[k]
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise TraceError(path, f"metadata.final_state.{k}", f"not a finite number ({v!r})")
            tail[k] = np.array([float(v)])
        tail["t_s"] = prev["t_s"] + dt
        tail["step"] = prev["step"] + 1
        _transitions(cages, veh, dt, prev, tail, row0, report, max_reported, with_dt=False)
        # a collision during the last step that its row's flag does not show
        _note(report, "collision", (tail["gap_m"] <= 0) & ~prev["collision"], tail, {"gap_m": tail["gap_m"]},
              max_reported)
        acc.collision |= bool(tail["gap_m"][0] <= 0)
    report.rows = row0
    report.summary = _summary(acc, cages, dt)
    return report


def _columns(path: Path, batch: pa.RecordBatch, row0: int) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for name, col in zip(batch.schema.names, batch.columns, strict=True):
        if col.null_count:
            bad = int(np.flatnonzero(np.asarray(col.is_null()))[0])
            raise TraceError(path, f"column {name}, row {row0 + bad}", "null value")
        out[name] = col.to_numpy(zero_copy_only=False)
    for name in ("t_s", *STATE_COLUMNS):
        nan = np.isnan(out[name])
        if nan.any():
            bad = int(np.flatnonzero(nan)[0])
            raise TraceError(path, f"column {name}, row {row0 + bad}", "NaN in a state column")
    return out


def _note(report: AuditReport, check: str, mask: np.ndarray, cols: dict[str, np.ndarray],
          values: dict[str, np.ndarray], max_reported: int) -> None:
    idx = np.flatnonzero(mask)
    if not idx.size:
        return
    report.counts[check] += int(idx.size)
    room = max_reported - sum(1 for v in report.violations if v.check == check)
    for i in idx[:max(0, room)]:
        report.violations.append(Violation(check, int(cols["step"][i]), float(cols["t_s"][i]),
                                           {k: float(v[i]) for k, v in values.items()}))


def _audit_chunk(path: Path, spec: CageSpec, veh: VehicleParams, dt: float, cols: dict[str, np.ndarray],
                 prev: dict[str, np.ndarray] | None, row0: int, report: AuditReport, acc: _Acc,
                 max_reported: int) -> None:
    t = cols["t_s"]
    t_all = t if prev is None else np.concatenate([prev["t_s"], t])
    back = np.diff(t_all) < 0
    if back.any():
        bad = int(np.flatnonzero(back)[0]) + (0 if prev is None else -1) + 1
        raise TraceError(path, f"column t_s, row {row0 + bad}", "time goes backwards")

    gap, vh, vl, act = cols["gap_m"], cols["v_host_mps"], cols["v_lead_mps"], cols["action"]
    res = runtime.evaluate(spec, gap, vh, vl, act)
    on = cols["cage_enabled"]
    brake, throttle = cols["brake"], cols["throttle"]

    # cage invariants, recomputed from the state
    short = np.zeros(gap.shape, bool)
    for c in spec.cages:
        short |= brake < res.cage_brake[c.name] - DEMAND_TOL
    short |= res.fault & ((brake != 1.0) | (throttle != 0.0))
    _note(report, "cage.demand", on & short, cols,
          {"brake": brake, "demand": res.demand, "throttle": throttle}, max_reported)
    _note(report, "cage.exclusive_pedals", (throttle > 0) & (brake > 0), cols,
          {"throttle": throttle, "brake": brake}, max_reported)
    for c in spec.cages:
        logged = cols[f"cage_{c.name}"]
        _note(report, "log.cage_demand", ~_close(logged, res.cage_brake[c.name]), cols,
              {f"logged_{c.name}": logged, f"recomputed_{c.name}": res.cage_brake[c.name]}, max_reported)
    _note(report, "log.th", ~_close(cols["th_s"], res.time_headway_s) & ~res.fault, cols,
          {"logged": cols["th_s"], "recomputed": res.time_headway_s}, max_reported)
    _note(report, "log.ttc", ~_close(cols["ttc_s"], res.time_to_collision_s) & ~res.fault, cols,
          {"logged": cols["ttc_s"], "recomputed": res.time_to_collision_s}, max_reported)

    # physics within a step: friction limits
    g = float(veh.gravity_mps2)
    mu, a_host, a_lead = cols["mu"], cols["a_host_mps2"], cols["a_lead_mps2"]
    # the lagged acceleration mixes commands of earlier steps, whose drag was that of an
    # earlier speed: bound the resistance by the fastest speed seen so far
    v_seen = np.maximum.accumulate(vh if prev is None else np.concatenate([prev["v_seen"], vh]))
    v_seen = v_seen if prev is None else v_seen[1:]
    cols["v_seen"] = v_seen
    resist = float(veh.aero_coefficient_per_m) * v_seen * v_seen + float(veh.rolling_resistance) * g
    beyond = (a_host < -(mu * g + resist) - KIN_TOL) | (a_host > mu * g + KIN_TOL) | (a_lead < -mu * g - KIN_TOL)
    _note(report, "kinematics.friction", beyond, cols, {"a_host_mps2": a_host, "a_lead_mps2": a_lead, "mu": mu},
          max_reported)
    _note(report, "collision", cols["collision"] | (gap <= 0), cols, {"gap_m": gap}, max_reported)

    # between steps, including the boundary with the previous chunk
    if prev is not None:
        merged = {k: np.concatenate([prev[k], cols[k]]) for k in cols}
        _transitions(spec, veh, dt, {k: v[:-1] for k, v in merged.items()},
                     {k: v[1:] for k, v in merged.items()}, row0, report, max_reported)
    elif t.size > 1:
        _transitions(spec, veh, dt, {k: v[:-1] for k, v in cols.items()},
                     {k: v[1:] for k, v in cols.items()}, row0, report, max_reported)
    _accumulate(acc, spec, cols, res)


def _transitions(spec: CageSpec, veh: VehicleParams, dt: float, a: dict[str, np.ndarray],
                 b: dict[str, np.ndarray], row0: int, report: AuditReport, max_reported: int,
                 with_dt: bool = True) -> None:
    """Checks between row k (``a``) and row k+1 (``b``); reported at row k+1."""
    at = {"step": b["step"], "t_s": b["t_s"]}
    if with_dt:
        bad_dt = (np.abs(np.diff(np.stack([a["t_s"], b["t_s"]]), axis=0)[0] - dt) > 1e-9) | (b["step"] - a["step"] != 1)
        _note(report, "kinematics.dt", bad_dt, at, {"dt_s": b["t_s"] - a["t_s"]}, max_reported)
    v_pred = np.maximum(a["v_host_mps"] + b["a_host_mps2"] * dt, 0.0)
    _note(report, "kinematics.host_speed", np.abs(b["v_host_mps"] - v_pred) > KIN_TOL, at,
          {"v_host_mps": b["v_host_mps"], "predicted": v_pred}, max_reported)
    if "a_lead_mps2" in a:
        vl_pred = np.maximum(a["v_lead_mps"] + a["a_lead_mps2"] * dt, 0.0)
        _note(report, "kinematics.lead_speed", np.abs(b["v_lead_mps"] - vl_pred) > KIN_TOL, at,
              {"v_lead_mps": b["v_lead_mps"], "predicted": vl_pred}, max_reported)
    gap_pred = a["gap_m"] + dt / 2 * (a["v_lead_mps"] + b["v_lead_mps"] - a["v_host_mps"] - b["v_host_mps"])
    _note(report, "kinematics.gap", np.abs(b["gap_m"] - gap_pred) > KIN_TOL * max(1.0, 1.0), at,
          {"gap_m": b["gap_m"], "predicted": gap_pred}, max_reported)


def _close(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Equal, or within LOG_RTOL (relative, absolute below 1); infinities equal by sign."""
    same = x == y  # the common case, and it covers equal infinities
    rest = np.flatnonzero(~same)
    if rest.size:
        xr, yr = x[rest], y[rest]
        with np.errstate(invalid="ignore"):
            same[rest] = np.abs(xr - yr) <= LOG_RTOL * np.maximum(np.abs(yr), 1.0)
    return same


def _accumulate(acc: _Acc, spec: CageSpec, cols: dict[str, np.ndarray], res: runtime.CageResult) -> None:
    gap, vrel = cols["gap_m"], cols["v_host_mps"] - cols["v_lead_mps"]
    th, ttc = res.time_headway_s, res.time_to_collision_s
    acc.n += gap.size
    acc.min_gap = min(acc.min_gap, float(gap.min()))
    acc.sum_gap += float(gap.sum())
    acc.max_vrel = max(acc.max_vrel, float(vrel.max()))
    acc.sum_vrel += float(vrel.sum())
    fin = np.isfinite(th) & ~res.fault
    if fin.any():
        acc.min_th = min(acc.min_th, float(th[fin].min()))
        acc.sum_th += float(th[fin].sum())
        acc.n_th += int(fin.sum())
    finttc = np.isfinite(ttc) & ~res.fault
    if finttc.any():
        acc.min_ttc = min(acc.min_ttc, float(ttc[finttc].min()))
    acc.interventions += int(cols["intervened"].sum())
    acc.faults += int(res.fault.sum())
    acc.collision |= bool((cols["collision"] | (gap <= 0)).any())
    ops = NumpyOps()
    # the metrics as the runtime computed them (+inf where infinite)
    ms = {Metric.TIME_HEADWAY: rules.MetricValue(th, np.isposinf(th)),
          Metric.TIME_TO_COLLISION: rules.MetricValue(ttc, np.isposinf(ttc))}
    with np.errstate(all="ignore"):
        for c in spec.cages:
            level = np.asarray(rules.segment_index(ops, c, ms[c.metric]), dtype=np.int64)
            acc.levels[c.name] += np.bincount(level[~res.fault], minlength=len(c.segments) + 1)


def _level_labels(spec: CageSpec) -> dict[str, list[str]]:
    out = {}
    short = {"time_headway": "TH", "time_to_collision": "TTC"}
    for c in spec.cages:
        m = short.get(c.metric.value, c.metric.value)
        b = [_decimal(x) for x in c.bounds]
        labels = [f"{m}<={b[0]}"] + [f"{b[i - 1]}<{m}<={b[i]}" for i in range(1, len(b))] + [f"{m}>{b[-1]}"]
        out[c.name] = labels
    return out


def _decimal(x: Fraction) -> str:
    """8/5 as "1.6" when it is a finite decimal, else as the fraction."""
    d = x.denominator
    while d % 2 == 0:
        d //= 2
    while d % 5 == 0:
        d //= 5
    if d != 1:
        return f"{x.numerator}/{x.denominator}"
    text = f"{float(x):.12f}".rstrip("0").rstrip(".")
    return text if Fraction(text) == x else f"{x.numerator}/{x.denominator}"


def _summary(acc: _Acc, spec: CageSpec, dt: float) -> dict[str, Any]:
    n = max(acc.n, 1)
    labels = _level_labels(spec)
    return {
        "steps": acc.n, "duration_s": acc.n * dt,
        "min_gap_m": acc.min_gap, "mean_gap_m": acc.sum_gap / n,
        "max_v_rel_mps": acc.max_vrel, "mean_v_rel_mps": acc.sum_vrel / n,
        "min_th_s": acc.min_th, "mean_th_s": acc.sum_th / max(acc.n_th, 1), "min_ttc_s": acc.min_ttc,
        "collisions": int(acc.collision), "interventions": acc.interventions,
        "intervention_rate": acc.interventions / n, "faults": acc.faults,
        "time_in_level": {c: dict(zip(labels[c], (acc.levels[c] / n).round(6).tolist(), strict=True))
                          for c in acc.levels},
    }
