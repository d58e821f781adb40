"""A saved adversarial case read back as untrusted input and replayed: the recorded actions
must reproduce its trace bit for bit (else it is a bug, never a finding), and the real
follower, loaded fresh, is replayed beside them."""

from __future__ import annotations

import hashlib
import io
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from cageverify.campaign.adversarial.adversary import SPEED_RANGES, AdversaryConfig, sim_config
from cageverify.errors import InputError, InternalError
from cageverify.io import load_json, printable, read_bytes, safe_component
from cageverify.sim.policies import Policy, ReplayPolicy
from cageverify.sim.rollout import rollout
from cageverify.sim.scenario import load as load_scenario
from cageverify.spec import resolve as resolve_spec
from cageverify.trace import read_meta


@dataclass(frozen=True)
class CaseReplay:
    case: str
    kind: str
    steps: int
    collided: bool
    collision_step: int | None
    exact: bool  # the recorded actions reproduce the saved trace bit for bit (always True: else InternalError)
    policy_checked: bool  # the real follower could be loaded and was replayed
    policy_matches: bool | None  # its replay equals the saved trace bit for bit
    policy_first_difference: str | None  # "column@step" of the first difference
    policy_collided: bool | None
    policy_max_action_diff: float | None  # over the common steps
    policy_first_action_diff: float | None  # |difference| of the first action that differs

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def _read_trace(path: Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    meta = read_meta(path)  # first: it refuses what is not a regular trace file of a sane size
    try:
        table = pq.read_table(path)
    except (OSError, ValueError, pa.ArrowException) as err:
        raise InputError(path, None, f"not a readable Parquet trace ({str(err).strip()[:160]})") from None
    missing = [c for c in ("step", "action", "collision") if c not in table.column_names]
    if missing:
        raise InputError(path, None, f"not a cageverify trace: no column {', '.join(missing)}")
    return {c: table.column(c).to_numpy() for c in table.column_names}, meta


#: a case's files are small (1,500 steps: 12 kB of actions, a 60 kB trace)
MAX_CASE_FILE_BYTES = 64 * 2**20
MAX_EPISODE_STEPS = 10**6


def read_case(folder: Path) -> dict[str, Any]:
    """A saved case's ``case.json``, checked field by field as untrusted input: its files
    must be plain names inside the case folder and match their recorded SHA-256, its spec
    a bundled one, its numbers of the right type and range. An InputError names the field."""
    src = folder / "case.json"
    case = load_json(src, max_bytes=2**20)
    if not isinstance(case, dict):
        raise InputError(src, None, f"expected a JSON object, got {type(case).__name__}")

    def get(key: str, kind: type | tuple[type, ...], where: str | None = None) -> Any:
        table = case if where is None else case.get(where)
        name = key if where is None else f"{where}.{key}"
        if not isinstance(table, dict):
            raise InputError(src, where, "missing, or not an object")
        v = table.get(key)
        if not isinstance(v, kind) or (isinstance(v, bool) and kind is not bool):
            raise InputError(src, name, "missing, or of the wrong type")
        return v

    files = {k: get(k, str, "files") for k in ("scenario", "actions", "trace")}
    for k, name in files.items():
        safe_component(name, src, f"files.{k}")
    digests = case.get("sha256")
    if digests is not None:
        if not isinstance(digests, dict):
            raise InputError(src, "sha256", "not an object")
        for name in files.values():
            want = digests.get(name)
            if want is None:
                continue
            got = hashlib.sha256(read_bytes(folder / name, max_bytes=MAX_CASE_FILE_BYTES)).hexdigest()
            if got != want:
                raise InputError(folder / name, None, f"does not match its SHA-256 in case.json "
                                                      f"({got[:12]}, recorded {str(want)[:12]})")
    spec_name = get("name", str, "spec")
    safe_component(spec_name, src, "spec.name")  # a bundled spec's name, never a path
    get("sha256", str, "spec")
    steps = get("episode_steps", int)
    if not 1 <= steps <= MAX_EPISODE_STEPS:
        raise InputError(src, "episode_steps", f"must be in [1, {MAX_EPISODE_STEPS}], got {steps}")
    get("cage_enabled", bool)
    speed = get("speed_range", str)
    if speed not in SPEED_RANGES:
        raise InputError(src, "speed_range", f"unknown speed range {printable(speed)[:40]!r} "
                                             f"(allowed: {', '.join(SPEED_RANGES)})")
    get("kind", str)
    ref = case.get("policy", {}).get("ref") if isinstance(case.get("policy"), dict) else None
    if "policy" in case and not isinstance(case["policy"], dict):
        raise InputError(src, "policy", "not an object")
    if ref is not None and (not isinstance(ref, str) or len(ref) > 4096 or "\0" in ref):
        raise InputError(src, "policy.ref", "not a policy reference (a string)")
    case.setdefault("policy", {})
    return case


def _read_actions(path: Path, steps: int) -> np.ndarray:
    """The recorded actions: a 1-D array of at most ``steps`` finite numbers in [-1, 1]."""
    data = read_bytes(path, max_bytes=MAX_CASE_FILE_BYTES)
    try:
        actions = np.load(io.BytesIO(data), allow_pickle=False)
    except (ValueError, OSError, EOFError) as err:
        raise InputError(path, None, f"not a NumPy array file ({str(err)[:120]})") from None
    if not isinstance(actions, np.ndarray) or actions.ndim != 1 or actions.dtype.kind not in "fiu":
        raise InputError(path, None, "expected a 1-D array of numbers")
    actions = actions.astype(np.float64)
    if actions.size > steps or not np.all(np.isfinite(actions)) or np.any(np.abs(actions) > 1):
        raise InputError(path, None, f"expected at most {steps} finite actions in [-1, 1]")
    return actions


def _first_difference(a: dict[str, np.ndarray], b: dict[str, np.ndarray], fa: dict[str, Any],
                      fb: dict[str, Any]) -> str | None:
    """``column@step`` where two traces first differ bit for bit, or None."""
    if set(a) != set(b):
        return f"columns {sorted(set(a) ^ set(b))}"
    first: tuple[int, str] | None = None
    for c in sorted(a):
        x, y = a[c], b[c]
        n = min(x.size, y.size)
        if x.dtype.kind == "f":
            diff = np.flatnonzero(x[:n].view(np.int64) != y[:n].view(np.int64))
        else:
            diff = np.flatnonzero(x[:n] != y[:n])
        k = int(diff[0]) if diff.size else (n if x.size != y.size else -1)
        if k >= 0 and (first is None or k < first[0]):
            first = (k, c)
    if first is not None:
        return f"{first[1]}@{first[0]}"
    for key in ("gap_m", "v_host_mps", "a_host_mps2", "v_lead_mps", "steps", "collided"):
        if fa.get(key) != fb.get(key) or type(fa.get(key)) is not type(fb.get(key)):
            return f"final_state.{key}"
    return None


def _case_dir(path: str | Path) -> Path:
    p = Path(path)
    return p.parent if p.suffix == ".json" else p


def replay_case(path: str | Path, *, policy: Policy | None = None, check_policy: bool = True) -> CaseReplay:
    """Replay a saved case; raise :class:`InternalError` unless it reproduces its trace exactly.

    The scenario runs through :func:`~cageverify.sim.rollout.rollout` with the
    recorded actions. With ``check_policy``, the real follower (``policy``, or
    the case's policy reference loaded fresh) drives the same scenario and the
    report says whether its trace matches too.
    """
    folder = _case_dir(path)
    case = read_case(folder)
    scn = load_scenario(folder / case["files"]["scenario"])
    actions = _read_actions(folder / case["files"]["actions"], case["episode_steps"])
    saved, saved_meta = _read_trace(folder / case["files"]["trace"])
    spec = resolve_spec(case["spec"]["name"])
    if spec.sha256 != case["spec"]["sha256"]:
        raise InputError(folder / "case.json", "spec.sha256", "the bundled spec is not the one the case ran with")
    cfg = AdversaryConfig(episode_steps=case["episode_steps"], cage_enabled=case["cage_enabled"],
                          spec=case["spec"]["name"])  # the scenario carries the initial state and the lead
    sim = sim_config(cfg, case["speed_range"])

    def run(p: Policy) -> tuple[dict[str, np.ndarray], dict[str, Any], bool]:
        with tempfile.TemporaryDirectory(prefix="cageverify-replay-") as tmp:
            rows = rollout(p, scenarios=[scn], spec=spec, cage_enabled=cfg.cage_enabled, config=sim,
                           trace_dir=tmp, trace_names=["replay"])
            cols, meta = _read_trace(Path(tmp) / "replay.parquet")
        return cols, meta, rows[0].collided

    cols, meta, collided = run(ReplayPolicy(actions))
    diff = _first_difference(saved, cols, saved_meta.get("final_state", {}), meta.get("final_state", {}))
    if diff is not None:
        raise InternalError(f"{folder}: the saved case does not replay (first difference: {diff})")
    hits = np.flatnonzero(saved["collision"])
    report: dict[str, Any] = {
        "case": str(folder), "kind": case["kind"], "steps": int(saved["step"].size), "collided": collided,
        "collision_step": int(hits[0]) if hits.size else None, "exact": True, "policy_checked": False,
        "policy_matches": None, "policy_first_difference": None, "policy_collided": None,
        "policy_max_action_diff": None, "policy_first_action_diff": None,
    }
    if check_policy:
        follower = policy
        ref = case["policy"].get("ref")
        if follower is None and ref is not None:
            from cageverify.campaign.policies import load

            follower = load(ref)
        if follower is not None:
            pcols, pmeta, pcoll = run(follower)
            pdiff = _first_difference(saved, pcols, saved_meta.get("final_state", {}), pmeta.get("final_state", {}))
            n = min(pcols["action"].size, saved["action"].size)
            d = np.abs(pcols["action"][:n] - saved["action"][:n])
            nz = np.flatnonzero(d)
            report.update(policy_checked=True, policy_matches=pdiff is None, policy_first_difference=pdiff,
                          policy_collided=pcoll, policy_max_action_diff=float(d.max()) if n else 0.0,
                          policy_first_action_diff=float(d[nz[0]]) if nz.size else 0.0)
    return CaseReplay(**report)


# ---------------------------------------------------------------- plots


__all__ = ["MAX_CASE_FILE_BYTES", "MAX_EPISODE_STEPS", "CaseReplay", "read_case", "replay_case"]
