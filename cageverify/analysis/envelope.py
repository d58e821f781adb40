"""The cage's safety envelope: one BMC query (:func:`cageverify.analysis.bmc.bmc`) per grid cell.

The grid spans host speed, time headway, closing speed (v_host - v_lead),
friction and the lead's maximum deceleration. What a cell is, explicitly:

* ``cells="box"`` (default): the grid point is the *centre* of a box of
  initial states, host speed +- ``half_widths[0]``, TH +- ``half_widths[1]``,
  closing speed +- ``half_widths[2]`` (by default half the spacing, so the boxes
  tile the grid); host acceleration 0. Friction and the lead's deceleration are
  the cell's exact values, not intervals. ``proved`` means *every* initial state
  of the box is proved; ``refuted`` means *some* state of the box (the
  counterexample's, given) collides;
* ``cells="point"``: the grid point alone.

Each cell is classified ``proved`` / ``refuted`` / ``unknown`` / ``error`` with
the meaning of :class:`~cageverify.analysis.bmc.BmcResult` (a bounded claim over
the horizon; ``unknown`` records how many steps *were* proved collision-free).

Results are cached on disk under a digest of everything they depend on (the
spec's SHA-256, vehicle parameters, grid, BMC configuration, encoding and
package version), so a rerun is instant; an interrupted run resumes from its
partial file. Cells run in ``jobs`` processes.
"""

from __future__ import annotations

import contextlib
import hashlib
import itertools
import json
import logging
import os
import time
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field, replace
from fractions import Fraction
from pathlib import Path
from typing import Any

from cageverify import __version__
from cageverify.analysis.bmc import (
    ENCODING_VERSION,
    BmcConfig,
    BmcInputError,
    BmcResult,
    Counterexample,
    InitialBox,
    LeadBounds,
    bmc,
    check_friction,
    write_counterexample,
)
from cageverify.errors import InputError
from cageverify.io import (
    atomic_write_text,
    die_with_parent,
    load_json,
    loads_json,
    package_digest,
    read_text,
)
from cageverify.prover.engine import ProofVerdict
from cageverify.sim.dynamics import VehicleParams
from cageverify.spec import CageSpec

log = logging.getLogger(__name__)

VERDICTS = (ProofVerdict.PROVED, ProofVerdict.REFUTED, ProofVerdict.UNKNOWN, ProofVerdict.ERROR)


def _fracs(xs: Sequence[object], what: str) -> tuple[Fraction, ...]:
    if isinstance(xs, str | bytes) or not isinstance(xs, Sequence) or not xs:
        raise BmcInputError(None, f"grid.{what}", "expected a non-empty sequence of numbers")
    out = []
    for x in xs:
        if isinstance(x, bool):
            raise BmcInputError(None, f"grid.{what}", f"not a number: {x!r}")
        try:
            out.append(Fraction(x) if not isinstance(x, float) else Fraction(str(x)))  # type: ignore[call-overload]
        except (TypeError, ValueError, OverflowError):
            raise BmcInputError(None, f"grid.{what}", f"not a finite number: {x!r}") from None
    if len(set(out)) != len(out):
        raise BmcInputError(None, f"grid.{what}", "values must be distinct")
    return tuple(sorted(out))


def _half_spacing(xs: tuple[Fraction, ...]) -> Fraction:
    if len(xs) < 2:
        return Fraction(0)
    return min(b - a for a, b in itertools.pairwise(xs)) / 2


@dataclass(frozen=True)
class EnvelopeGrid:
    """The grid: 5 speeds x 5 headways x 3 closing speeds x 4 frictions x 2 decelerations = 600 cells."""

    v_host_mps: tuple[Fraction, ...] = (Fraction(10), Fraction(15), Fraction(20), Fraction(25), Fraction(30))
    time_headway_s: tuple[Fraction, ...] = (Fraction(1), Fraction(3, 2), Fraction(2), Fraction(5, 2), Fraction(3))
    closing_mps: tuple[Fraction, ...] = (Fraction(-3), Fraction(0), Fraction(3))
    friction: tuple[Fraction, ...] = (Fraction(2, 5), Fraction(3, 5), Fraction(4, 5), Fraction(1))
    lead_decel_mps2: tuple[Fraction, ...] = (Fraction(3), Fraction(6))  # [m/s^2] a_min = -decel
    lead_a_max_mps2: Fraction = Fraction(2)  # [m/s^2] the lead's largest acceleration
    cells: str = "box"  # "box" or "point"
    #: half widths of a box cell (speed [m/s], TH [s], closing [m/s]); None: half the grid spacing
    half_widths: tuple[Fraction, Fraction, Fraction] | None = None

    def __post_init__(self) -> None:
        for n in ("v_host_mps", "time_headway_s", "closing_mps", "friction", "lead_decel_mps2"):
            object.__setattr__(self, n, _fracs(getattr(self, n), n))
        if self.cells not in ("box", "point"):
            raise BmcInputError(None, "grid.cells", f"expected 'box' or 'point', got {self.cells!r}")
        for mu in self.friction:
            check_friction(mu)
        if any(d <= 0 for d in self.lead_decel_mps2):
            raise BmcInputError(None, "grid.lead_decel_mps2", "decelerations must be positive")
        object.__setattr__(self, "lead_a_max_mps2", Fraction(self.lead_a_max_mps2))
        if self.half_widths is None:
            hw = (_half_spacing(self.v_host_mps), _half_spacing(self.time_headway_s), _half_spacing(self.closing_mps))
        else:
            if len(self.half_widths) != 3:
                raise BmcInputError(None, "grid.half_widths", "expected (speed, headway, closing)")
            hw = tuple(Fraction(x) for x in self.half_widths)  # type: ignore[assignment]
            if any(x < 0 for x in hw):
                raise BmcInputError(None, "grid.half_widths", "must not be negative")
        object.__setattr__(self, "half_widths", hw)
        for c in self.cell_params():  # every cell must be a valid query
            self.box(c)

    def cell_params(self) -> list[dict[str, Fraction]]:
        return [{"v_host_mps": v, "time_headway_s": th, "closing_mps": cl, "friction": mu, "lead_decel_mps2": d}
                for mu in self.friction for d in self.lead_decel_mps2 for cl in self.closing_mps
                for th in self.time_headway_s for v in self.v_host_mps]

    def box(self, c: Mapping[str, Fraction]) -> InitialBox:
        hv, hth, hc = self.half_widths if self.cells == "box" else (Fraction(0),) * 3  # type: ignore[misc]
        v, th, cl = c["v_host_mps"], c["time_headway_s"], c["closing_mps"]
        return InitialBox(v_host_mps=(v - hv, v + hv), time_headway_s=(th - hth, th + hth),
                          closing_mps=(cl - hc, cl + hc))

    def __len__(self) -> int:
        return (len(self.v_host_mps) * len(self.time_headway_s) * len(self.closing_mps) * len(self.friction)
                * len(self.lead_decel_mps2))

    def to_json(self) -> dict[str, Any]:
        return {"v_host_mps": [str(x) for x in self.v_host_mps],
                "time_headway_s": [str(x) for x in self.time_headway_s],
                "closing_mps": [str(x) for x in self.closing_mps], "friction": [str(x) for x in self.friction],
                "lead_decel_mps2": [str(x) for x in self.lead_decel_mps2],
                "lead_a_max_mps2": str(self.lead_a_max_mps2), "cells": self.cells,
                "half_widths": [str(x) for x in self.half_widths or ()]}

    @staticmethod
    def from_json(doc: Mapping[str, Any]) -> EnvelopeGrid:
        return EnvelopeGrid(**{k: tuple(Fraction(x) for x in doc[k]) for k in
                               ("v_host_mps", "time_headway_s", "closing_mps", "friction", "lead_decel_mps2")},
                            lead_a_max_mps2=Fraction(doc["lead_a_max_mps2"]), cells=doc["cells"],
                            half_widths=tuple(Fraction(x) for x in doc["half_widths"]))  # type: ignore[arg-type]


#: the envelope's BMC defaults: small paving and z3 work budgets, 512 random adversaries, a
#: cell refined into at most 4 zonotope runs
#: per cell (the grid must fit in minutes; budgets count work, so the grid's verdicts are the
#: same on any machine under any load)
ENVELOPE_CONFIG = BmcConfig(z3_rlimit=15_000, paving_budget=6_000, search_candidates=512, zonotope_runs=4)


@dataclass(frozen=True)
class EnvelopeCell:
    index: int
    v_host_mps: Fraction
    time_headway_s: Fraction
    closing_mps: Fraction
    friction: Fraction
    lead_decel_mps2: Fraction
    verdict: ProofVerdict
    method: str
    proved_steps: int
    horizon_steps: int
    seconds: float
    reason: str | None
    counterexample: Counterexample | None = None
    certified: bool | None = None
    files: str | None = None  # folder of the counterexample's files
    reproducible: bool = True  # False: the wall-clock guard cut it short

    @property
    def collision_step(self) -> int | None:
        return None if self.counterexample is None else self.counterexample.steps

    def to_json(self) -> dict[str, Any]:
        return {"index": self.index, "v_host_mps": str(self.v_host_mps), "time_headway_s": str(self.time_headway_s),
                "closing_mps": str(self.closing_mps), "friction": str(self.friction),
                "lead_decel_mps2": str(self.lead_decel_mps2), "verdict": self.verdict.value, "method": self.method,
                "proved_steps": self.proved_steps, "horizon_steps": self.horizon_steps,
                "seconds": round(self.seconds, 4), "reason": self.reason, "certified": self.certified,
                "collision_step": self.collision_step, "files": self.files, "reproducible": self.reproducible,
                "counterexample": None if self.counterexample is None else self.counterexample.to_json()}

    @staticmethod
    def from_json(d: Mapping[str, Any]) -> EnvelopeCell:
        return EnvelopeCell(
            index=int(d["index"]), v_host_mps=Fraction(d["v_host_mps"]), time_headway_s=Fraction(d["time_headway_s"]),
            closing_mps=Fraction(d["closing_mps"]), friction=Fraction(d["friction"]),
            lead_decel_mps2=Fraction(d["lead_decel_mps2"]), verdict=ProofVerdict(d["verdict"]), method=str(d["method"]),
            proved_steps=int(d["proved_steps"]), horizon_steps=int(d["horizon_steps"]), seconds=float(d["seconds"]),
            reason=d["reason"], certified=d.get("certified"), files=d.get("files"),
            reproducible=bool(d.get("reproducible", True)),
            counterexample=None if d.get("counterexample") is None else Counterexample.from_json(d["counterexample"]))


@dataclass(frozen=True)
class EnvelopeResult:
    spec_name: str
    spec_sha256: str
    digest: str
    grid: EnvelopeGrid
    config: BmcConfig
    dt_s: Fraction
    cells: tuple[EnvelopeCell, ...]
    seconds: float  # wall time of the run that computed it
    jobs: int
    cached: bool = False  # loaded from the cache instead of computed
    out_dir: str | None = None
    files: Mapping[str, str] = field(default_factory=dict)

    def counts(self) -> dict[ProofVerdict, int]:
        c = Counter(cell.verdict for cell in self.cells)
        return {v: c.get(v, 0) for v in VERDICTS}

    def to_json(self) -> dict[str, Any]:
        return {"spec": {"name": self.spec_name, "sha256": self.spec_sha256}, "digest": self.digest,
                "version": __version__, "encoding": ENCODING_VERSION, "grid": self.grid.to_json(),
                "config": _config_json(self.config), "dt_s": str(self.dt_s),
                "counts": {v.value: n for v, n in self.counts().items()}, "seconds": round(self.seconds, 3),
                "jobs": self.jobs, "cells": [c.to_json() for c in self.cells]}

    @staticmethod
    def from_json(doc: Mapping[str, Any], *, cached: bool = False, out_dir: str | None = None) -> EnvelopeResult:
        cfg = doc["config"]
        return EnvelopeResult(
            spec_name=doc["spec"]["name"], spec_sha256=doc["spec"]["sha256"], digest=doc["digest"],
            grid=EnvelopeGrid.from_json(doc["grid"]),
            config=BmcConfig(**{**{k: v for k, v in cfg.items() if k in BmcConfig.__dataclass_fields__},
                                "margin_m": Fraction(cfg["margin_m"])}),
            dt_s=Fraction(doc["dt_s"]), cells=tuple(EnvelopeCell.from_json(c) for c in doc["cells"]),
            seconds=float(doc["seconds"]), jobs=int(doc["jobs"]), cached=cached, out_dir=out_dir)


def _config_json(cfg: BmcConfig) -> dict[str, Any]:
    d = asdict(cfg)
    d["margin_m"] = str(cfg.margin_m)
    return d


#: package parts the envelope's verdicts cannot depend on
_NOT_ENVELOPE_CODE = ("cli.py", "cli/", "plot.py", "evidence.py", "evidence/", "records.py", "records/", "report/",
                      "campaign/", "train/", "audit.py", "onnx_policy.py", "onnx_policy/")


def envelope_digest(spec: CageSpec, grid: EnvelopeGrid, config: BmcConfig, params: VehicleParams) -> str:
    """What a cached result depends on, hashed: the cages' content (not the file's hash:
    a spec built in code keeps the file's), the vehicle, the grid, the budgets and the
    code that decides the cells (everything but rendering, reporting and the CLI)."""
    key = {"spec": spec.content_digest, "vehicle": params.to_json(), "grid": grid.to_json(),
           "config": _config_json(config), "encoding": ENCODING_VERSION, "version": __version__,
           "code": package_digest(_NOT_ENVELOPE_CODE)}
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()


def default_cache_dir() -> Path:
    from cageverify.kernel import cache_dir

    return cache_dir() / "envelope"


# ------------------------------------------------------------------ running


def _run_cell(spec: CageSpec, grid: EnvelopeGrid, config: BmcConfig, params: VehicleParams, index: int,
              c: Mapping[str, Fraction], cex_root: str | None) -> EnvelopeCell:
    box = grid.box(c)
    lead = LeadBounds(a_min_mps2=-c["lead_decel_mps2"], a_max_mps2=grid.lead_a_max_mps2)
    folder = None if cex_root is None else str(Path(cex_root) / f"cell{index:04d}")
    r: BmcResult = bmc(spec, box, c["friction"], lead=lead, params=params, config=config, replay_dir=None)
    files = None
    if r.counterexample is not None and folder is not None:
        write_counterexample(r.counterexample, folder)
        files = folder
    return EnvelopeCell(index=index, verdict=r.verdict, method=r.method, proved_steps=r.proved_steps,
                        horizon_steps=r.horizon_steps, seconds=r.seconds, reason=r.reason,
                        counterexample=r.counterexample, certified=None if r.replay is None else r.replay.certified,
                        files=files, reproducible=r.reproducible, **c)


def _worker(args: tuple[Any, ...]) -> list[EnvelopeCell]:
    spec, grid, config, params, batch, cex_root = args
    logging.getLogger("cageverify").setLevel(logging.WARNING)
    return [_run_cell(spec, grid, config, params, i, c, cex_root) for i, c in batch]


def run_envelope(spec: CageSpec, *, grid: EnvelopeGrid | None = None, config: BmcConfig | None = None,
                 params: VehicleParams | None = None, out_dir: str | Path | None = None, jobs: int = 1,
                 progress: Callable[[int, int], None] | None = None, cache_dir: str | Path | None = None,
                 use_cache: bool = True) -> EnvelopeResult:
    """BMC on every cell of the grid (module docstring), cached; ``jobs`` processes.

    With ``out_dir``: ``envelope.json`` and, per refuted cell, its counterexample
    (``counterexamples/cellNNNN/`` with scenario.toml, actions.npy, counterexample.json).
    """
    start = time.perf_counter()
    g = grid or EnvelopeGrid()
    cfg = config or ENVELOPE_CONFIG
    p = params or VehicleParams()
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise BmcInputError(None, "jobs", "must be a positive integer")
    digest = envelope_digest(spec, g, cfg, p)
    cdir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    final = cdir / f"envelope-{digest[:32]}.json"
    partial = cdir / f"envelope-{digest[:32]}.partial.jsonl"
    out = Path(out_dir) if out_dir is not None else None
    cex_root = str(out / "counterexamples") if out is not None else None
    params_list = g.cell_params()
    total = len(params_list)
    if use_cache and final.is_file():
        try:
            doc = load_json(final, max_bytes=256 * 2**20, allow_nan=True)
            if doc.get("digest") == digest:
                res = EnvelopeResult.from_json(doc, cached=True, out_dir=None if out is None else str(out))
                if progress is not None:
                    progress(total, total)
                return _finish(res, out, cex_root, write_cells=True)
        except (InputError, OSError, ValueError, KeyError, TypeError, AttributeError):
            log.warning("ignoring an unreadable cache file %s", final)
    done: dict[int, EnvelopeCell] = {}
    if use_cache and partial.is_file():
        try:
            lines = read_text(partial, max_bytes=256 * 2**20).splitlines()
        except InputError:
            log.warning("ignoring an unreadable partial log %s", partial)
            lines = []
        for line in lines:
            try:
                cell = EnvelopeCell.from_json(loads_json(line, partial, allow_nan=True))
            except (InputError, ValueError, KeyError, TypeError, AttributeError):
                continue
            if 0 <= cell.index < total:
                done[cell.index] = cell
    todo = [(i, c) for i, c in enumerate(params_list) if i not in done]
    if progress is not None:
        progress(len(done), total)
    cdir.mkdir(parents=True, exist_ok=True)
    with open(partial, "a", encoding="utf-8") as log_file:
        def record(cells: Sequence[EnvelopeCell]) -> None:
            for cell in cells:
                done[cell.index] = cell
                log_file.write(json.dumps(cell.to_json()) + "\n")
            log_file.flush()
            if progress is not None:
                progress(len(done), total)

        if jobs == 1 or len(todo) <= 1:
            for i, c in todo:
                record([_run_cell(spec, g, cfg, p, i, c, cex_root)])
        else:
            import multiprocessing

            # small batches, interleaved so both workers see a mix of cheap and costly cells
            batches = [todo[k::max(1, len(todo) // 4)] for k in range(max(1, len(todo) // 4))]
            # fork where there is one (no __main__ guard needed in the caller; z3 and the
            # compiled kernels run no threads of their own here), spawn elsewhere
            methods = multiprocessing.get_all_start_methods()
            ctx = multiprocessing.get_context("fork" if "fork" in methods else "spawn")
            with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=die_with_parent,
                                     initargs=(os.getpid(),)) as pool:  # no worker outlives a killed run
                futs = [pool.submit(_worker, (spec, g, cfg, p, b, cex_root)) for b in batches]
                for f in as_completed(futs):
                    record(f.result())
    cells = tuple(done[i] for i in range(total))
    res = EnvelopeResult(spec_name=spec.name, spec_sha256=spec.sha256, digest=digest, grid=g, config=cfg,
                         dt_s=p.dt_s, cells=cells, seconds=time.perf_counter() - start, jobs=jobs,
                         out_dir=None if out is None else str(out))
    atomic_write_text(final, json.dumps(res.to_json()) + "\n")
    with contextlib.suppress(OSError):
        os.remove(partial)
    return _finish(res, out, cex_root, write_cells=False)


def _finish(res: EnvelopeResult, out: Path | None, cex_root: str | None, *, write_cells: bool) -> EnvelopeResult:
    """Write envelope.json (and, for a cached result, the counterexample files) to out_dir."""
    if out is None:
        return res
    cells = list(res.cells)
    if write_cells and cex_root is not None:
        for k, cell in enumerate(cells):
            if cell.counterexample is not None:
                folder = Path(cex_root) / f"cell{cell.index:04d}"
                if not (folder / "scenario.toml").is_file():
                    write_counterexample(cell.counterexample, folder)
                cells[k] = replace(cell, files=str(folder))
    res = replace(res, cells=tuple(cells), out_dir=str(out))
    path = out / "envelope.json"
    atomic_write_text(path, json.dumps(res.to_json(), indent=1) + "\n")
    return replace(res, files={**res.files, "json": str(path)})


# ------------------------------------------------------------------ standstill

#: the standstill query: host and lead at rest, this gap [m], this many steps (30 s)
STANDSTILL_GAP_M = (Fraction(2), Fraction(3))
STANDSTILL_STEPS = 750


def standstill(spec: CageSpec, frictions: Sequence[Fraction], *, params: VehicleParams | None = None,
               out_dir: str | Path | None = None, config: BmcConfig | None = None) -> list[dict[str, Any]]:
    """Per friction: can a policy drive a host at rest into a lead at rest 2-3 m ahead
    within 30 s? A TH/TTC cage sees TH = TTC = +inf at rest and brakes nothing, so this
    is where such a cage is weakest; a grid of moving states never asks it. Every
    counterexample is replayed (by :func:`bmc`) and written to ``out_dir/standstill/mu*``;
    ``out_dir/standstill.json`` gets the rows."""
    p = params or VehicleParams()
    cfg = replace(config or BmcConfig(), horizon_steps=STANDSTILL_STEPS)
    box = InitialBox(v_host_mps=(Fraction(0), Fraction(0)), gap_m=STANDSTILL_GAP_M,
                     closing_mps=(Fraction(0), Fraction(0)))
    rows: list[dict[str, Any]] = []
    for mu in frictions:
        folder = None if out_dir is None else Path(out_dir) / "standstill" / f"mu{_fmt(mu)}"
        r = bmc(spec, box, mu, lead=LeadBounds(), params=p, config=cfg, replay_dir=None)
        if r.counterexample is not None and folder is not None:
            write_counterexample(r.counterexample, folder)
        cex = r.counterexample
        rows.append({"friction": str(mu), "gap_m": [str(x) for x in STANDSTILL_GAP_M],
                     "horizon_steps": STANDSTILL_STEPS, "verdict": r.verdict.value, "method": r.method,
                     "refutation_model": r.refutation_model, "reproducible": r.reproducible,
                     "budget": dict(r.budget),
                     "proved_steps": r.proved_steps, "seconds": round(r.seconds, 3), "reason": r.reason,
                     "collision_step": None if cex is None else cex.steps,
                     "source": None if cex is None else cex.source,
                     "files": None if cex is None or folder is None else str(folder)})
    if out_dir is not None:
        atomic_write_text(Path(out_dir) / "standstill.json", json.dumps(rows, indent=1) + "\n")
    return rows


def render_standstill(rows: Sequence[Mapping[str, Any]], dt_s: Fraction = Fraction(1, 25)) -> str:
    lines = [f"standstill: host and lead at rest, gap {rows[0]['gap_m'][0]}-{rows[0]['gap_m'][1]} m, "
             f"{rows[0]['horizon_steps'] * float(dt_s):g} s, any policy" if rows else "standstill: not run"]
    for r in rows:
        when = "" if r["collision_step"] is None else f", contact after {r['collision_step'] * float(dt_s):.2f} s"
        how = f" ({r['source']})" if r["source"] else (f" ({r['reason']})" if r["reason"] else "")
        model = r.get("refutation_model")
        verdict = r["verdict"] + (" (float64 only)" if model == "float64" else
                                  " (exact model)" if model == "exact" else "")
        guard = "" if r.get("reproducible", True) else " [wall-clock guard: NOT reproducible]"
        lines.append(f"  mu {float(Fraction(r['friction'])):g}: {verdict} by {r['method']}{when}{how}{guard}")
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------ rendering


def _fmt(x: Fraction) -> str:
    return f"{float(x):g}"


def render_summary(result: EnvelopeResult) -> str:
    """A plain-text table: counts per friction and lead deceleration, then the totals."""
    g = result.grid
    dt = float(result.dt_s)
    hw = g.half_widths or (Fraction(0),) * 3
    cell_word = (f"box cells (v +-{_fmt(hw[0])} m/s, TH +-{_fmt(hw[1])} s, closing +-{_fmt(hw[2])} m/s)"
                 if g.cells == "box" else "point cells")
    n = result.config.horizon_steps
    lines = [
        f"envelope of {result.spec_name}: {len(result.cells)} {cell_word}",
        f"horizon {n} steps ({n * dt:g} s), lead acceleration in [-decel, {_fmt(g.lead_a_max_mps2)}] m/s^2, "
        f"per cell: {result.config.search_candidates} random adversaries, {256 * result.config.cem_rounds} "
        f"cross-entropy candidates, {result.config.zonotope_runs} zonotope runs, paving "
        f"{result.config.paving_budget} boxes, z3 {result.config.z3_rlimit} resource units",
        "",
        f" {'mu':>5} {'decel':>6} {'proved':>7} {'refuted':>8} {'unknown':>8} {'error':>6}   earliest collision [s]",
    ]
    for mu in g.friction:
        for d in g.lead_decel_mps2:
            cs = [c for c in result.cells if c.friction == mu and c.lead_decel_mps2 == d]
            cnt = Counter(c.verdict for c in cs)
            steps = [c.collision_step for c in cs if c.verdict is ProofVerdict.REFUTED and c.collision_step]
            first = f"{min(steps) * dt:.2f}" if steps else "-"
            lines.append(f" {_fmt(mu):>5} {_fmt(d):>6} {cnt[ProofVerdict.PROVED]:>7} {cnt[ProofVerdict.REFUTED]:>8} "
                         f"{cnt[ProofVerdict.UNKNOWN]:>8} {cnt[ProofVerdict.ERROR]:>6}   {first}")
    tot = result.counts()
    unk = [c.proved_steps for c in result.cells if c.verdict is ProofVerdict.UNKNOWN]
    lines.append(f" {'total':>12} {tot[ProofVerdict.PROVED]:>7} {tot[ProofVerdict.REFUTED]:>8} {tot[ProofVerdict.UNKNOWN]:>8} "
                 f"{tot[ProofVerdict.ERROR]:>6}")
    lines.append("")
    refuted = [c for c in result.cells if c.verdict is ProofVerdict.REFUTED]
    if refuted:
        exact = sum(1 for c in refuted if c.certified is True)
        lines.append(f"refuted cells: {exact} of {len(refuted)} certified in the exact real-arithmetic model"
                     + ("" if exact == len(refuted) else
                        f", {len(refuted) - exact} in the float64 simulator only"))
    guarded = sum(1 for c in result.cells if not c.reproducible)
    if guarded:
        lines.append(f"NOT reproducible: {guarded} cell(s) cut short by the wall-clock guard")
    if unk:
        lines.append(f"unknown cells: no collision proved for the first {min(unk) * dt:g}-{max(unk) * dt:g} s "
                     f"(median {sorted(unk)[len(unk) // 2] * dt:g} s) of the horizon")
    src = "loaded from the cache" if result.cached else f"computed in {result.seconds:.1f} s with {result.jobs} job(s)"
    lines.append(f"{src}; digest {result.digest[:16]}")
    return "\n".join(lines) + "\n"


_COLORS = {ProofVerdict.PROVED: "#2e7d32", ProofVerdict.REFUTED: "#c62828", ProofVerdict.UNKNOWN: "#9e9e9e", ProofVerdict.ERROR: "#000000"}


def plot_envelope(result: EnvelopeResult, path: str | Path) -> Path:
    """Speed x headway heat maps, one panel per (friction, lead deceleration, closing speed).

    Refuted cells show the counterexample's collision time [s]; unknown cells
    the proved collision-free time [s] (">= t")."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    from cageverify.plot import save_figure

    g = result.grid
    dt = float(result.dt_s)
    cols = [(d, cl) for d in g.lead_decel_mps2 for cl in g.closing_mps]
    rows = list(g.friction)
    fig, axes = plt.subplots(len(rows), len(cols), figsize=(2.6 * len(cols) + 1, 2.3 * len(rows) + 1),
                             squeeze=False, sharex=True, sharey=True)
    code = {v: k for k, v in enumerate(VERDICTS)}
    cmap = ListedColormap([_COLORS[v] for v in VERDICTS])
    index = {(c.friction, c.lead_decel_mps2, c.closing_mps, c.time_headway_s, c.v_host_mps): c for c in result.cells}
    for r, mu in enumerate(rows):
        for k, (d, cl) in enumerate(cols):
            ax = axes[r][k]
            img = [[code[index[(mu, d, cl, th, v)].verdict] for v in g.v_host_mps] for th in g.time_headway_s]
            ax.imshow(img, cmap=cmap, vmin=-0.5, vmax=len(VERDICTS) - 0.5, origin="lower", aspect="auto")
            for yi, th in enumerate(g.time_headway_s):
                for xi, v in enumerate(g.v_host_mps):
                    cell = index[(mu, d, cl, th, v)]
                    if cell.verdict is ProofVerdict.REFUTED and cell.collision_step:
                        txt = f"{cell.collision_step * dt:.1f}"
                    elif cell.verdict is ProofVerdict.UNKNOWN:
                        txt = f">={cell.proved_steps * dt:.1f}"
                    else:
                        txt = ""
                    ax.text(xi, yi, txt, ha="center", va="center", fontsize=6, color="white")
            ax.set_xticks(range(len(g.v_host_mps)), [_fmt(v) for v in g.v_host_mps], fontsize=7)
            ax.set_yticks(range(len(g.time_headway_s)), [_fmt(t) for t in g.time_headway_s], fontsize=7)
            ax.set_title(f"mu {_fmt(mu)}, decel {_fmt(d)}, closing {_fmt(cl)}", fontsize=8)
            if r == len(rows) - 1:
                ax.set_xlabel("host speed [m/s]", fontsize=7)
            if k == 0:
                ax.set_ylabel("TH [s]", fontsize=7)
    axes[0][-1].legend(handles=[Patch(color=_COLORS[v], label=v.value) for v in VERDICTS], loc="upper left",
                       bbox_to_anchor=(1.02, 1.0), fontsize=7, frameon=False)
    fig.suptitle(f"{result.spec_name}: collision within {result.config.horizon_steps * dt:g} s? "
                 f"(text: collision time / proved-safe time [s])", fontsize=9)
    return save_figure(fig, path)


__all__ = ["ENVELOPE_CONFIG", "STANDSTILL_GAP_M", "STANDSTILL_STEPS", "EnvelopeCell", "EnvelopeGrid", "EnvelopeResult",
           "envelope_digest", "plot_envelope", "render_standstill", "render_summary", "run_envelope", "standstill"]
