"""SHA-256 fingerprints of the files and folders a record is about, and digest lists (a
committed list of many files' hashes, for traces too large to commit).
"""

from __future__ import annotations

import hashlib
import json
import os
import stat
from collections.abc import Mapping, Sequence
from pathlib import Path

from cageverify.errors import InputError
from cageverify.evidence.parsing import FieldReader, json_type
from cageverify.evidence.schema import (
    MAX_DIGESTS_BYTES,
    SKIP_NAMES,
    SKIP_SUFFIXES,
    EvidenceError,
    json_value,
)
from cageverify.io import atomic_write_text, check_regular_file, load_json

# ------------------------------------------------------------------ hashing


def sha256_file(path: Path) -> str:
    """SHA-256 of a regular file's bytes, streamed (artefacts can be large). A FIFO, a
    socket or a device is an EvidenceError, never opened for a blocking read."""
    try:
        check_regular_file(path, None, max_bytes=None)
    except InputError as e:
        raise EvidenceError(path, None, e.problem) from None
    h = hashlib.sha256()
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0))
    with os.fdopen(fd, "rb") as f:
        if not stat.S_ISREG(os.fstat(fd).st_mode):  # swapped for a FIFO since the check
            raise EvidenceError(path, None, "is not a regular file (a FIFO, socket or device): refused, it "
                                "could block")
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _tree_files(folder: Path) -> list[tuple[str, Path]]:
    out: list[tuple[str, Path]] = []
    for dirpath, dirnames, filenames in os.walk(folder, followlinks=False):
        dirnames[:] = sorted(d for d in dirnames if d not in SKIP_NAMES)
        for name in filenames:
            if name in SKIP_NAMES or name.endswith(SKIP_SUFFIXES):
                continue
            p = Path(dirpath) / name
            if p.is_file():
                out.append((p.relative_to(folder).as_posix(), p))
    return sorted(out)


def sha256_path(path: Path) -> str:
    """SHA-256 of a file's bytes; of a folder, over ``"<sha256>  <relative path>\\n"``
    for every file in it, sorted by path (caches such as ``__pycache__`` skipped)."""
    if path.is_dir():
        h = hashlib.sha256()
        for rel, p in _tree_files(path):
            h.update(f"{sha256_file(p)}  {rel}\n".encode())
        return h.hexdigest()
    return sha256_file(path)


class Hasher:
    """Memoised :func:`sha256_path` for one report build (many records cite the same files)."""

    def __init__(self) -> None:
        self._memo: dict[Path, str | None] = {}

    def __call__(self, path: Path) -> str | None:
        """The hash, or None when nothing is at ``path``; a file that cannot be read is an
        EvidenceError naming it."""
        key = path.resolve()
        if key not in self._memo:
            try:
                self._memo[key] = sha256_path(key) if key.exists() else None
            except OSError as e:
                raise EvidenceError(path, None, f"cannot read: {e.strerror or e}") from None
        return self._memo[key]


def relative_path(path: str | Path, root: Path, what: str) -> tuple[str, Path]:
    p = Path(path)
    full = (p if p.is_absolute() else root / p).resolve()
    try:
        rel = full.relative_to(root.resolve())
    except ValueError:
        raise EvidenceError(str(path), what, f"not inside the root {root}") from None
    if not full.exists():
        raise EvidenceError(str(path), what, "does not exist: cannot fingerprint it")
    return rel.as_posix(), full

# ------------------------------------------------------------------ digest lists

DIGESTS_KIND = "cageverify.digests"


def write_digests(path: str | Path, root: str | Path, files: Sequence[str | Path], *,
                  details: Mapping[str, Mapping[str, object]] | None = None, about: str = "",
                  hasher: Hasher | None = None) -> Path:
    """Write (atomically) a digest list: the SHA-256 of each of ``files`` (inside ``root``,
    stored relative to it), with optional per-file ``details`` (keyed by the path as given
    or relative) and a one-line ``about``. A record cites it as an artefact instead of
    files too large to keep in the repository; the report then checks each listed file
    that is present against its digest (see :func:`status`)::

        {"schema": 1, "kind": "cageverify.digests", "about": "...",
         "files": [{"path": "campaigns/x/t0.parquet", "sha256": "...", ...details}]}
    """
    root_p = Path(root)
    h = hasher or Hasher()
    rows = []
    seen: set[str] = set()
    for f in files:
        rel, full = relative_path(f, root_p, "files")
        if rel in seen:
            raise EvidenceError(str(f), "files", "listed twice")
        seen.add(rel)
        if full.is_dir():
            raise EvidenceError(str(f), "files", "a digest list names files, not folders")
        extra = dict((details or {}).get(str(f), (details or {}).get(rel, {})))
        clash = sorted({"path", "sha256"} & extra.keys())
        if clash:
            raise EvidenceError(str(f), f"details.{clash[0]}", "reserved for the digest list itself")
        sha = h(full)
        assert sha is not None  # relative_path checked that it exists
        rows.append({"path": rel, "sha256": sha, **json_value(extra, f"details[{rel}]")})
    doc = {"schema": 1, "kind": DIGESTS_KIND, "about": about, "files": sorted(rows, key=lambda r: r["path"])}
    atomic_write_text(path, json.dumps(doc, sort_keys=True, indent=1, ensure_ascii=False, allow_nan=False) + "\n")
    return Path(path)


def read_digests(path: str | Path) -> list[tuple[str, str]]:
    """(path, sha256) of every file a digest list names; an EvidenceError naming the field
    when it is not one."""
    p = Path(path)
    if not os.path.lexists(p):
        raise EvidenceError(p, None, "no such digest list")
    try:
        doc = load_json(p, max_bytes=MAX_DIGESTS_BYTES)
    except InputError as e:
        raise EvidenceError(p, None, f"not a readable digest list ({e.problem})") from None
    r = FieldReader(str(p))
    if not isinstance(doc, dict) or doc.get("kind") != DIGESTS_KIND:
        raise r.fail("kind", f"not a digest list (kind {DIGESTS_KIND!r} expected)")
    if doc.get("schema") != 1:
        raise r.fail("schema", f"unsupported schema {doc.get('schema')!r} (this cageverify reads 1)")
    rows = doc.get("files")
    if not isinstance(rows, list):
        raise r.fail("files", f"must be a list, not {json_type(rows)}")
    out = []
    for i, row in enumerate(rows):
        if not isinstance(row, dict):
            raise r.fail(f"files[{i}]", f"must be an object, not {json_type(row)}")
        for k in ("path", "sha256"):
            if k not in row:
                raise r.fail(f"files[{i}].{k}", "missing")
        out.append((r.relpath(row["path"], f"files[{i}].path"), r.sha(row["sha256"], f"files[{i}].sha256")))
    return out
