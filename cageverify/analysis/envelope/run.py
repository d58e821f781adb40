"""Running the envelope: its cells as shards (:mod:`cageverify.shards`), local or on Ray.

The grid's cells are cut into shards of ``shard_cells`` consecutive cells. A shard
carries everything its cells depend on as JSON (the cages, the vehicle, the grid,
the budgets, the policy's path and fingerprint), so a Ray worker needs nothing but
the package (and, with a policy in the loop, the policy's folder at the same path).
A cell's verdict is a function of the cell alone (its budgets count work, its
searches are seeded by the query), so the result is the same bit for bit whatever
the shard size, backend or number of jobs (tests/test_envelope_shards.py).

The shards live in the cache (``envelope-<digest>.shards/``) until the whole grid is
done: a run killed at any point resumes from its finished shards; then the result is
written as one file (``envelope-<digest>.json``) and the shards are removed.
"""

from __future__ import annotations

import contextlib
import json
import logging
import shutil
import time
from collections.abc import Callable, Mapping
from dataclasses import replace
from fractions import Fraction
from pathlib import Path
from typing import Any

from cageverify import shards
from cageverify.analysis.bmc import (
    BmcConfig,
    BmcInputError,
    BmcResult,
    LeadBounds,
    bmc,
    write_counterexample,
)
from cageverify.analysis.envelope.grid import (
    ENVELOPE_CONFIG,
    EnvelopeCell,
    EnvelopeGrid,
    EnvelopeResult,
    config_from_json,
    config_json,
    default_cache_dir,
    envelope_digest,
    not_code,
)
from cageverify.errors import InputError
from cageverify.io import atomic_write_text, load_json
from cageverify.sim.dynamics import VehicleParams
from cageverify.spec import Cage, CageSpec, Metric, Segment

log = logging.getLogger(__name__)

#: the most cells in a shard (a shard of the paper's grid takes 10-60 s)
SHARD_CELLS = 25
#: a small grid is cut into at least this many shards, so that the jobs share it (the
#: plan depends on the grid alone, never on the jobs: a run resumed with other jobs
#: finds the same shards)
MIN_SHARDS = 16
TASK = "cageverify.analysis.envelope.run:cells_task"


# ------------------------------------------------------------------ what a shard carries


def spec_json(spec: CageSpec) -> dict[str, Any]:
    """The cages as exact JSON (what :attr:`CageSpec.content_digest` hashes, plus the names
    messages use)."""
    return {"name": spec.name, "description": spec.description, "source": spec.source, "sha256": spec.sha256,
            "cages": [{"name": c.name, "metric": c.metric.value, "above": str(c.above),
                       "segments": [[str(s.upto), str(s.slope), str(s.intercept)] for s in c.segments]}
                      for c in spec.cages]}


def spec_from_json(doc: Mapping[str, Any]) -> CageSpec:
    cages = tuple(Cage(name=c["name"], metric=Metric(c["metric"]), above=Fraction(c["above"]),
                       segments=tuple(Segment(Fraction(u), Fraction(s), Fraction(i)) for u, s, i in c["segments"]))
                  for c in doc["cages"])
    return CageSpec(name=doc["name"], description=doc["description"], cages=cages, source=doc["source"],
                    sha256=doc["sha256"])


def policy_identity(path: str | Path) -> dict[str, str]:
    """{"path", "class", "sha256"} of a policy to put in the loop (a shipped policy folder, its
    policy.json, or an ONNX controller with its card), loading it once; a network the
    zonotope cannot bound is refused here, before any cell runs."""
    from cageverify.analysis.bmc.policy import load_loop_policy
    from cageverify.sim.rollout import policy_fingerprint

    cls, sha = policy_fingerprint(load_loop_policy(path))
    return {"path": str(path), "class": cls, "sha256": sha}


def _load_policy(identity: Mapping[str, str]) -> Any:
    from cageverify.analysis.bmc.policy import load_loop_policy
    from cageverify.sim.rollout import policy_fingerprint

    loaded = load_loop_policy(identity["path"])
    if policy_fingerprint(loaded) != (identity["class"], identity["sha256"]):
        raise BmcInputError(identity["path"], None, "the policy changed on disk since the envelope started "
                                                    "(its weights' SHA-256 differs)")
    return loaded


def _run_cell(spec: CageSpec, grid: EnvelopeGrid, config: BmcConfig, params: VehicleParams, index: int,
              c: Mapping[str, Fraction], policy: Any = None, cage: bool = True) -> EnvelopeCell:
    box = grid.box(c)
    lead = LeadBounds(a_min_mps2=-c["lead_decel_mps2"], a_max_mps2=grid.lead_a_max_mps2)
    if policy is None:
        r: BmcResult = bmc(spec, box, c["friction"], lead=lead, params=params, config=config, replay_dir=None)
    else:
        from cageverify.analysis.bmc.policy import bmc_policy

        policy.reset()
        r = bmc_policy(spec, box, c["friction"], policy, cage=cage, lead=lead, params=params, config=config)
    return EnvelopeCell(index=index, verdict=r.verdict, method=r.method, proved_steps=r.proved_steps,
                        horizon_steps=r.horizon_steps, seconds=r.seconds, reason=r.reason,
                        counterexample=r.counterexample, certified=None if r.replay is None else r.replay.certified,
                        reproducible=r.reproducible, v_host_mps=c["v_host_mps"], time_headway_s=c["time_headway_s"],
                        closing_mps=c["closing_mps"], friction=c["friction"], lead_decel_mps2=c["lead_decel_mps2"])


def cells_task(params: Mapping[str, Any], work_dir: Path) -> dict[str, Any]:
    """The shard task: the cells ``params["cells"]`` of the grid, as JSON rows."""
    logging.getLogger("cageverify").setLevel(logging.WARNING)
    spec = spec_from_json(params["spec"])
    grid = EnvelopeGrid.from_json(params["grid"])
    config = config_from_json(params["config"])
    vehicle = VehicleParams(**{k: Fraction(v) for k, v in params["vehicle"].items()})
    policy = None if params["policy"] is None else _load_policy(params["policy"])
    all_cells = grid.cell_params()
    rows = [_run_cell(spec, grid, config, vehicle, i, all_cells[i], policy, params["cage"]).to_json()
            for i in params["cells"]]
    return {"cells": rows}


# ------------------------------------------------------------------ the run


def run_envelope(spec: CageSpec, *, grid: EnvelopeGrid | None = None, config: BmcConfig | None = None,
                 params: VehicleParams | None = None, out_dir: str | Path | None = None, jobs: int = 1,
                 progress: Callable[[int, int], None] | None = None, cache_dir: str | Path | None = None,
                 use_cache: bool = True, backend: str = "local", address: str | None = None,
                 shard_cells: int | None = None, policy: str | Path | None = None,
                 cage: bool = True) -> EnvelopeResult:
    """BMC on every cell of the grid (the package docstring), cached and resumable; the
    shards run in ``jobs`` local processes or on Ray (``backend``, ``address``).

    ``policy``: a shipped policy folder put in the loop instead of the adversarial policy
    (:func:`~cageverify.analysis.bmc.policy.bmc_policy`), with the cage on or off.
    ``shard_cells``: cells per shard (default: the grid in at least :data:`MIN_SHARDS`
    shards of at most :data:`SHARD_CELLS` cells).
    With ``out_dir``: ``envelope.json`` and, per refuted cell, its counterexample
    (``counterexamples/cellNNNN/`` with scenario.toml, actions.npy, counterexample.json).
    """
    start = time.perf_counter()
    g = grid or EnvelopeGrid()
    cfg = config or ENVELOPE_CONFIG
    p = params or VehicleParams()
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise BmcInputError(None, "jobs", "must be a positive integer")
    total = len(g)
    if shard_cells is None:
        shard_cells = max(1, min(SHARD_CELLS, -(-total // MIN_SHARDS)))
    if isinstance(shard_cells, bool) or not isinstance(shard_cells, int) or shard_cells < 1:
        raise BmcInputError(None, "shard_cells", "must be a positive integer")
    ident = None if policy is None else policy_identity(policy)
    digest = envelope_digest(spec, g, cfg, p, ident, cage)
    cdir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    final = cdir / f"envelope-{digest[:32]}.json"
    folder = cdir / f"envelope-{digest[:32]}.shards"
    out = Path(out_dir) if out_dir is not None else None
    if use_cache and final.is_file():
        try:
            doc = load_json(final, max_bytes=256 * 2**20, allow_nan=True)
            if doc.get("digest") == digest:
                res = EnvelopeResult.from_json(doc, cached=True, out_dir=None if out is None else str(out))
                if progress is not None:
                    progress(total, total)
                return _finish(res, out)
        except (InputError, OSError, ValueError, KeyError, TypeError, AttributeError):
            log.warning("ignoring an unreadable cache file %s", final)
    common = {"spec": spec_json(spec), "grid": g.to_json(), "config": config_json(cfg), "vehicle": p.to_json(),
              "policy": ident, "cage": cage, "digest": digest}
    plan = [shards.Shard(key=f"cells{k:05d}", task=TASK, not_code=not_code(ident),
                         params={**common, "cells": list(range(k, min(k + shard_cells, total)))})
            for k in range(0, total, shard_cells)]
    sizes = {s.key: len(s.params["cells"]) for s in plan}
    done = {"cells": 0}

    def shard_done(n: int, of: int, key: str) -> None:
        if key == "(resumed)":  # the shards finished by an earlier run, counted at once
            done["cells"] = sum(sizes[s.key] for s in plan if shards.finished(folder, s) is not None)
        else:
            done["cells"] += sizes[key]
        if progress is not None:
            progress(min(done["cells"], total), total)

    if not use_cache and folder.exists():
        shutil.rmtree(folder)
    results = shards.run(plan, folder, backend=backend, jobs=jobs, address=address,
                         meta={"what": "envelope", "spec": spec.name, "digest": digest}, progress=shard_done)
    rows = [row for r in results for row in r["cells"]]
    cells = tuple(EnvelopeCell.from_json(row) for row in rows)
    if [c.index for c in cells] != list(range(total)):
        raise BmcInputError(folder, None, "the shards do not cover the grid once each (a corrupted shard folder: "
                                          "remove it)")
    res = EnvelopeResult(spec_name=spec.name, spec_sha256=spec.sha256, digest=digest, grid=g, config=cfg,
                         dt_s=p.dt_s, cells=cells, seconds=time.perf_counter() - start, jobs=jobs,
                         out_dir=None if out is None else str(out), policy=ident, cage=cage)
    cdir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(final, json.dumps(res.to_json()) + "\n")
    with contextlib.suppress(OSError):
        shutil.rmtree(folder)
    return _finish(res, out)


def _finish(res: EnvelopeResult, out: Path | None) -> EnvelopeResult:
    """Write envelope.json and every counterexample's files (``counterexamples/cellNNNN``)
    to ``out``, the files written afresh so that none is left from another run."""
    if out is None:
        return res
    cex_root = out / "counterexamples"
    cells = list(res.cells)
    for k, cell in enumerate(cells):
        if cell.counterexample is not None:
            folder = cex_root / f"cell{cell.index:04d}"
            write_counterexample(cell.counterexample, folder)
            cells[k] = replace(cell, files=str(folder))
    res = replace(res, cells=tuple(cells), out_dir=str(out))
    path = out / "envelope.json"
    atomic_write_text(path, json.dumps(res.to_json(), indent=1) + "\n")
    return replace(res, files={**res.files, "json": str(path)})


__all__ = ["MIN_SHARDS", "SHARD_CELLS", "cells_task", "policy_identity", "run_envelope", "spec_from_json", "spec_json"]
