"""Work as a set of independent shards, run locally or on Ray, resumable: the test
campaigns (:mod:`cageverify.campaign`) and the closed-loop envelope
(:mod:`cageverify.analysis.envelope`) both run on it.

A :class:`Shard` names a task (``"module:function"``) and JSON parameters.
The task is called as ``function(params, work_dir)`` in a fresh, empty
``work_dir``; it returns a JSON-able result and may leave files there
(traces, saved cases). The runner gathers the result *and the files* back to
the driver, the same way for every backend, and writes them under the
campaign folder:

    OUT/campaign.json          the manifest: every shard's key and digest
    OUT/shards/<key>.json      one finished shard: its digest and result
    OUT/<key>/...              the files the shard produced

A shard is finished when its result file exists with the digest of its
definition (task, parameters) and of the cageverify source it runs (results
of other code are never reused: those shards run again); a rerun skips finished shards, so a campaign interrupted at any
point resumes from them, and a campaign grown by more policies runs only
theirs. A folder whose shard of the same name was defined differently is
refused (``--fresh`` starts over).

A campaign folder is written as a whole or not at all, shard by shard: a shard's files are
gathered into a hidden staging folder beside ``OUT/<key>/`` and renamed into place, and only
then is its result file written (atomically). A reader therefore sees a shard either finished
(its result and every file it names) or not at all, and a run killed at any point leaves no
result that names files it did not write; the next run simply runs that shard again. A
folder is locked for the whole run (:func:`locked`): a second run into it is refused at once.
The summary a campaign writes from the results (tables, figures) is one set too
(:func:`summary_set`), and ``--fresh`` removes it before the results it describes.

Backends:

* ``local``: ``jobs`` worker processes (``spawn``; ``jobs = 1`` runs in this
  process), each killed by the kernel if this process dies, even by SIGKILL;
* ``ray``: one Ray task per shard on the cluster at ``address`` (``None``
  starts a local Ray instance with ``jobs`` CPUs). Files come back in the
  task's return value, so workers need no shared file system.

Tasks are deterministic functions of their parameters, and each shard runs
alone in its worker, so the results are the same bit for bit whichever
backend ran them (tested).
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import hashlib
import importlib
import json
import multiprocessing as mp
import os
import re
import shutil
import tempfile
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cageverify import __version__
from cageverify.errors import InputError
from cageverify.io import (
    atomic_write_bytes,
    atomic_write_text,
    die_with_parent,
    folder_lock,
    loads_json,
    output_set,
    package_digest,
    read_text,
)

BACKENDS = ("local", "ray")
#: package parts a campaign's numbers cannot depend on (they only render, prove or report)
CAMPAIGN_NOT_CODE = ("cli/", "plot.py", "evidence/", "report/", "analysis/", "prover/")
_KEY = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")


class CampaignError(InputError):
    """A campaign folder or backend that cannot be used."""


@dataclass(frozen=True)
class Shard:
    key: str  # unique in the campaign, file-name safe
    task: str  # "module:function"
    params: dict[str, Any] = field(default_factory=dict)
    #: package parts the task's result cannot depend on (left out of its code digest)
    not_code: tuple[str, ...] = CAMPAIGN_NOT_CODE

    def __post_init__(self) -> None:
        if not _KEY.match(self.key):
            raise ValueError(f"shard key {self.key!r} is not file-name safe")
        if self.task.count(":") != 1:
            raise ValueError(f"shard task {self.task!r} is not 'module:function'")

    @property
    def definition(self) -> str:
        """SHA-256 of what the shard is asked to compute: task and parameters."""
        doc = json.dumps({"task": self.task, "params": self.params}, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(doc.encode()).hexdigest()

    @property
    def digest(self) -> str:
        """SHA-256 of its definition and of the code that computes it (:func:`code_digest`):
        a stored result with another digest is never reused."""
        doc = json.dumps({"definition": self.definition, "cageverify": __version__,
                          "code": code_digest(self.not_code)},
                         sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(doc.encode()).hexdigest()


def code_digest(not_code: tuple[str, ...] = CAMPAIGN_NOT_CODE) -> str:
    """SHA-256 of the cageverify source a shard runs, all but ``not_code`` (for a campaign:
    simulator, rules, policies, campaigns, bundled specs and scenario sets): a finished
    shard computed by other code is not reused."""
    return package_digest(not_code)


def key_part(label: str) -> str:
    """A policy label (``ddpg_sc/seed0``) as part of a file-name safe shard key."""
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in label)


Gathered = tuple[dict[str, Any], dict[str, bytes]]  # (result, files by relative path)


def execute(task: str, params: dict[str, Any]) -> Gathered:
    """Run one task in a fresh folder; return its result and every file it wrote."""
    module, _, name = task.partition(":")
    fn: Callable[[dict[str, Any], Path], dict[str, Any]] = getattr(importlib.import_module(module), name)
    work = Path(tempfile.mkdtemp(prefix="cageverify-shard-"))
    try:
        result = fn(params, work)
        files = {p.relative_to(work).as_posix(): p.read_bytes()
                 for p in sorted(work.rglob("*")) if p.is_file()}
    finally:
        shutil.rmtree(work, ignore_errors=True)
    # results travel as JSON: what a Ray worker returns and what is stored are the same text
    return json.loads(json.dumps(result, allow_nan=True)), files


def _manifest(shards: Sequence[Shard], meta: dict[str, Any]) -> dict[str, Any]:
    return {"cageverify": __version__, "code_sha256": code_digest(shards[0].not_code) if shards else code_digest(),
            "meta": meta,
            "shards": [{"key": s.key, "task": s.task, "definition": s.definition, "digest": s.digest}
                       for s in shards]}


#: the largest shard result file read back (a naturalistic shard of 60 episodes is ~250 kB)
_MAX_RESULT_BYTES = 256 * 2**20

#: the campaign folder's lock (re-entrant: the CLI holds it around a whole campaign)
locked = folder_lock


def _manifest_definitions(path: Path) -> dict[str, str]:
    """The shard definitions of an existing manifest, by key; an unreadable or malformed one
    is a CampaignError (never a traceback, never a hang on a FIFO)."""
    try:
        old = loads_json(read_text(path), path)
    except InputError as err:
        raise CampaignError(path, None, f"unreadable campaign manifest ({err.problem})") from None
    rows = old.get("shards", []) if isinstance(old, dict) else None
    if not isinstance(rows, list):
        raise CampaignError(path, "shards", "not a campaign manifest (expected a list of shards)")
    before: dict[str, str] = {}
    for i, row in enumerate(rows):
        if not isinstance(row, dict) or not isinstance(row.get("key"), str) \
                or not isinstance(row.get("definition", ""), str):
            raise CampaignError(path, f"shards[{i}]", "not a shard entry (expected key and definition strings)")
        if "definition" in row:
            before[row["key"]] = row["definition"]
    return before


def _check_folder(out: Path, shards: Sequence[Shard], meta: dict[str, Any]) -> None:
    keys = [s.key for s in shards]
    if len(set(keys)) != len(keys):
        raise ValueError("shard keys must be unique")
    path = out / "campaign.json"
    new = _manifest(shards, meta)
    if os.path.lexists(path):
        # shards may be added to a campaign (another policy), but a shard of the same name
        # must mean the same computation, or its stored result would be taken for the new one
        # (results of other code are simply run again: finished() compares the full digest)
        before = _manifest_definitions(path)
        for s in new["shards"]:
            if before.get(s["key"], s["definition"]) != s["definition"]:
                raise CampaignError(path, f"shards.{s['key']}", "this folder holds a different campaign "
                                    "(other scenarios, settings or policy weights under the same name); "
                                    "use a new output folder or --fresh")
    atomic_write_text(path, json.dumps(new, indent=2) + "\n")


def finished(out: Path, shard: Shard) -> dict[str, Any] | None:
    """The stored result of a shard, if it finished with this definition."""
    path = out / "shards" / f"{shard.key}.json"
    try:  # a missing, torn, foreign or non-file result (a FIFO) is simply not finished
        doc = loads_json(read_text(path, max_bytes=_MAX_RESULT_BYTES), path, allow_nan=True)
    except InputError:
        return None
    if not isinstance(doc, dict) or doc.get("digest") != shard.digest or not isinstance(doc.get("result"), dict):
        return None
    return doc["result"]


def _staging(out: Path, shard: Shard) -> Path:
    """Where a shard's files are gathered before they are renamed to ``out/<key>`` (hidden,
    beside it, so the rename stays on one file system)."""
    return out / f".{shard.key}.staging"


def _store(out: Path, shard: Shard, gathered: Gathered) -> dict[str, Any]:
    """Write a finished shard as a whole: files staged, the old folder and result dropped, the
    staged folder renamed into place, and the result file last (it names the files)."""
    result, files = gathered
    dest, marker, staging = out / shard.key, out / "shards" / f"{shard.key}.json", _staging(out, shard)
    if staging.exists():
        shutil.rmtree(staging)  # left by a run killed while it gathered this shard
    staging.mkdir(parents=True)
    try:
        for rel, data in files.items():
            atomic_write_bytes(staging / rel, data)
        marker.unlink(missing_ok=True)  # an older result no longer describes the folder from here on
        if dest.exists():
            shutil.rmtree(dest)  # leftovers of an interrupted or older run of this shard
        if files:
            os.replace(staging, dest)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    doc = {"key": shard.key, "task": shard.task, "digest": shard.digest, "params": shard.params,
           "files": sorted(files), "result": result}
    atomic_write_text(marker, json.dumps(doc, indent=2, allow_nan=True) + "\n")
    return result


def run(shards: Sequence[Shard], out_dir: str | Path, *, backend: str = "local", jobs: int = 1,
        address: str | None = None, meta: dict[str, Any] | None = None, fresh: bool = False,
        summary: Sequence[str] = (), progress: Callable[[int, int, str], None] | None = None
        ) -> list[dict[str, Any]]:
    """Run every unfinished shard; return all results in shard order.

    ``progress(done, total, key)`` is called as shards finish (finished ones
    from an earlier run count at once). The folder is locked for the run (:func:`locked`).
    ``summary`` names (glob patterns) the files of OUT that summarise the results, written
    as one set by :func:`summary_set`: ``fresh`` removes them first, so that no summary
    describes results that are gone.
    """
    if backend not in BACKENDS:
        raise CampaignError(None, "backend", f"unknown backend {backend!r} (allowed: {', '.join(BACKENDS)})")
    if jobs < 1:
        raise CampaignError(None, "jobs", f"must be at least 1, got {jobs}")
    out = Path(out_dir)
    with locked(out, "out_dir"):
        return _run(shards, out, backend=backend, jobs=jobs, address=address, meta=meta or {}, fresh=fresh,
                    summary=summary, progress=progress)


#: where a campaign's summary set is assembled (:func:`summary_set`)
SUMMARY_PENDING = ".summary-pending"


def summary_set(out_dir: str | Path) -> contextlib.AbstractContextManager[Path]:
    """Write a campaign's summary files (tables, figures) as a whole or not at all: the
    block writes them into the yielded folder, and they replace the old ones together when
    it ends (:func:`cageverify.io.output_set`)."""
    return output_set(out_dir, SUMMARY_PENDING)


def _run(shards: Sequence[Shard], out: Path, *, backend: str, jobs: int, address: str | None,
         meta: dict[str, Any], fresh: bool, summary: Sequence[str],
         progress: Callable[[int, int, str], None] | None) -> list[dict[str, Any]]:
    if fresh:
        # summaries first, then results, so that nothing ever names what was already removed
        derived = [p for pattern in summary for p in sorted(out.glob(pattern))]
        for p in [out / SUMMARY_PENDING, *derived, out / "shards", out / "campaign.json",
                  *(out / s.key for s in shards), *(_staging(out, s) for s in shards)]:
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink(missing_ok=True)
    _check_folder(out, shards, meta)
    results: dict[str, dict[str, Any]] = {}
    todo = []
    for s in shards:
        r = finished(out, s)
        if r is None:
            todo.append(s)
        else:
            results[s.key] = r
    total = len(shards)
    if progress is not None and results:
        progress(len(results), total, "(resumed)")
    for shard, gathered in _dispatch(todo, backend, jobs, address):
        results[shard.key] = _store(out, shard, gathered)
        if progress is not None:
            progress(len(results), total, shard.key)
    return [results[s.key] for s in shards]


def _dispatch(todo: Sequence[Shard], backend: str, jobs: int, address: str | None
              ) -> Iterator[tuple[Shard, Gathered]]:
    if not todo:
        return
    if backend == "ray":
        yield from _ray(todo, jobs, address)
    elif jobs == 1 or len(todo) == 1:
        for s in todo:
            yield s, execute(s.task, s.params)
    else:
        ctx = mp.get_context("spawn")  # no forked torch/numba state in the workers
        # each worker asks the kernel to kill it when this process dies (even by SIGKILL): a
        # killed campaign leaves no workers running on. PDEATHSIG follows the thread that
        # started the worker, which is the thread running this generator for the whole pool.
        with cf.ProcessPoolExecutor(max_workers=min(jobs, len(todo)), mp_context=ctx,
                                    initializer=die_with_parent, initargs=(os.getpid(),)) as pool:
            futs = {pool.submit(execute, s.task, s.params): s for s in todo}
            try:
                for f in cf.as_completed(futs):
                    yield futs[f], f.result()
            except BaseException:
                for f in futs:
                    f.cancel()
                raise


def _ray(todo: Sequence[Shard], jobs: int, address: str | None) -> Iterator[tuple[Shard, Gathered]]:
    try:
        import ray
    except ImportError:
        raise CampaignError(None, "backend", "ray is not installed (pip install 'cageverify[ray]')") from None
    started = False
    if not ray.is_initialized():
        kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False,
                                  "configure_logging": False}
        if address is None:
            kwargs["num_cpus"] = jobs
            # workers import cageverify from the same environment as this driver
            kwargs["runtime_env"] = {"env_vars": {k: v for k, v in os.environ.items()
                                                  if k in ("CAGEVERIFY_CACHE", "PYTHONPATH")}}
        try:
            ray.init(address=address, **kwargs)
        except Exception as err:  # ConnectionError and Ray's own errors
            raise CampaignError(None, "address", f"cannot connect to Ray at {address or 'a new local instance'}: "
                                f"{str(err).splitlines()[0] if str(err) else type(err).__name__}") from None
        started = True
    try:
        remote = ray.remote(num_cpus=1, max_retries=0)(execute)
        refs = {remote.remote(s.task, s.params): s for s in todo}
        pending = list(refs)
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for ref in ready:
                yield refs[ref], ray.get(ref)
    finally:
        if started:
            ray.shutdown()
