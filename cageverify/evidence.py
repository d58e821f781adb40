"""Evidence records: one JSON file per result-producing run, re-checkable at report time.

A record says what ran (the command line, the versions of cageverify, Python
and the packages that matter, the code version), what it found (a verdict, a
flat dict of named figures, optional named sub-results called *checks*, optional
tables), what it produced (artefacts, each with its SHA-256) and what it was
about (role -> file or folder, each with its SHA-256: the spec, the policy
weights, the config, the code). The safety case (:mod:`cageverify.report`)
cites records by id and recomputes every hash when it is built
(:func:`status`), so a report can never present a result about files that have
changed since, or whose outputs are gone.

Records are deterministic: keys sorted, no timestamp unless one is given
explicitly (``created``), paths relative to a root with ``/`` separators.
The code version is read from ``.git`` *files* (HEAD, refs, the index and loose
objects) without running git, so building a record never touches the repository.

Example (abridged)::

    {
      "schema": 1,
      "id": "EV-prove-kuutti2021",
      "kind": "prove",
      "verdict": "fail",
      "figures": {"proved": 14, "refuted": 1, "counterexample": "TH.continuity: ..."},
      "checks": [{"name": "TH.range", "verdict": "pass", "detail": ""}, ...],
      "artefacts": [{"path": "proofs/kuutti2021/ledger.json", "sha256": "..."}],
      "about": {"spec": {"path": "cageverify/specs/kuutti2021.toml", "sha256": "..."}},
      "run": {"command": ["cageverify", "prove"], "code": {"commit": "...", "dirty": false},
              "versions": {"cageverify": "0.1.0", "python": "3.11.9", "packages": {...}}},
      "recheck": ["cageverify", "prove"]
    }
"""

from __future__ import annotations

import datetime
import hashlib
import json
import math
import mmap
import numbers
import os
import platform
import re
import stat
import struct
import zlib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import Enum
from importlib import metadata
from pathlib import Path
from typing import Any

from cageverify import __version__
from cageverify.errors import InputError
from cageverify.io import atomic_write_text, check_regular_file, load_json, loads_json, read_text

SCHEMA = 1

#: the largest evidence record and digest list read [bytes] (the committed ones are under 1 MiB)
MAX_RECORD_BYTES = 16 * 2**20
MAX_DIGESTS_BYTES = 64 * 2**20

#: packages whose versions every record carries when they are installed
DEFAULT_PACKAGES = ("numpy", "z3-solver", "cvc5", "torch", "numba", "gymnasium", "onnx",
                    "onnxruntime", "pyarrow", "hypothesis", "reportlab")

#: names skipped when a folder is fingerprinted (caches, never content)
_SKIP_NAMES = frozenset({"__pycache__", ".git", ".mypy_cache", ".pytest_cache", ".ruff_cache",
                         ".hypothesis", ".DS_Store"})
_SKIP_SUFFIXES = (".pyc", ".pyo")

_ID_RE = re.compile(r"^EV-[A-Za-z0-9][A-Za-z0-9._-]*$")
_SHA_RE = re.compile(r"^[0-9a-f]{64}$")

Figure = str | int | float | bool


class EvidenceError(InputError):
    """An evidence record that cannot be read, or arguments that cannot make one."""


class Kind(Enum):
    """What kind of run produced a record (a closed list: add a member for a new command)."""

    PROVE = "prove"
    CHECK_LEDGER = "check_ledger"
    PROPERTY_TESTS = "property_tests"
    TESTS = "tests"
    MUTATION = "mutation"
    BACKEND_AGREEMENT = "backend_agreement"
    AUDIT = "audit"
    SIMULATE = "simulate"
    TRAIN = "train"
    RESULTS = "results"
    EVALUATE_NATURALISTIC = "evaluate.naturalistic"
    EVALUATE_ADVERSARIAL = "evaluate.adversarial"
    EVALUATE_NCAP = "evaluate.ncap"
    REPLAY = "replay"
    ENVELOPE = "envelope"
    RSS = "rss"
    REPAIR = "repair"
    BENCH = "bench"


class Verdict(Enum):
    """What the run concluded about what it checked."""

    PASS = "pass"
    FAIL = "fail"
    INCONCLUSIVE = "inconclusive"

    @classmethod
    def from_exit_code(cls, code: int) -> Verdict:
        """The cageverify (and pytest) convention: 0 pass, 1 fail, anything else inconclusive."""
        return {0: cls.PASS, 1: cls.FAIL}.get(code, cls.INCONCLUSIVE)


class State(Enum):
    """A record's standing when the report is built (:func:`status`)."""

    SUPPORTED = "supported"        # current, and the verdict is pass
    FAILED = "failed"              # current, and the verdict is fail
    INCONCLUSIVE = "inconclusive"  # current, and the verdict is inconclusive
    STALE = "stale"                # an artefact or an 'about' file changed since the run
    MISSING = "missing"            # no record, or an artefact / 'about' file is gone


@dataclass(frozen=True)
class CodeVersion:
    """The code a run used: a git commit, and whether tracked files differed from it.

    ``dirty`` is None when it could not be determined (objects that cannot be
    read); ``date`` is the commit's committer date (ISO 8601), None when unknown.
    """

    commit: str = "unknown"
    dirty: bool | None = None
    date: str | None = None

    def describe(self) -> str:
        tail = {True: " (dirty)", False: "", None: " (dirty: unknown)"}[self.dirty]
        when = f" of {self.date}" if self.date else ""
        return f"{self.commit}{when}{tail}"


@dataclass(frozen=True)
class Fingerprint:
    """A file or folder, relative to the root, and its SHA-256 (see :func:`sha256_path`)."""

    path: str
    sha256: str
    caption: str = ""  # artefacts only: the caption of a figure in the report
    lists: bool = False  # artefacts only: a digest list (:func:`write_digests`) of files not kept


@dataclass(frozen=True)
class Check:
    """A named sub-result of a run, e.g. one proof obligation, with its own verdict."""

    name: str
    verdict: Verdict
    detail: str = ""  # a counterexample or a reason


@dataclass(frozen=True)
class Table:
    """A table of results to reproduce in the report (e.g. the paper's Table 3)."""

    title: str
    columns: tuple[str, ...]
    rows: tuple[tuple[Figure, ...], ...]


@dataclass(frozen=True)
class Run:
    """What ran: the command, the versions, the code version."""

    command: tuple[str, ...]
    cageverify: str
    python: str
    packages: Mapping[str, str]
    code: CodeVersion


@dataclass(frozen=True)
class Evidence:
    """One evidence record (schema :data:`SCHEMA`)."""

    id: str
    kind: Kind
    verdict: Verdict
    run: Run
    title: str = ""
    figures: Mapping[str, Figure] = field(default_factory=dict)
    checks: tuple[Check, ...] = ()
    tables: tuple[Table, ...] = ()
    artefacts: tuple[Fingerprint, ...] = ()
    about: Mapping[str, Fingerprint] = field(default_factory=dict)
    recheck: tuple[str, ...] = ()
    created: str | None = None
    budgets: Mapping[str, Any] = field(default_factory=dict)  # the work budgets the run used
    reproducible: bool = True  # False: a wall-clock guard cut a verdict short

    def check(self, name: str) -> Check | None:
        return next((c for c in self.checks if c.name == name), None)

    def failure_detail(self, check: str | None = None) -> str:
        """The counterexample or reason behind a fail / inconclusive verdict, if recorded."""
        if check is not None:
            c = self.check(check)
            if c is not None and c.detail:
                return c.detail
            for key in (f"{check}.counterexample", f"{check}.reason"):
                if key in self.figures:
                    return str(self.figures[key])
            return ""
        for key in ("counterexample", "reason"):
            if key in self.figures:
                return str(self.figures[key])
        bad = [c for c in self.checks if c.verdict is not Verdict.PASS]
        return "; ".join(f"{c.name} {c.verdict.value}" + (f": {c.detail}" if c.detail else "")
                         for c in bad)

    def to_json(self) -> dict[str, Any]:
        return {
            "schema": SCHEMA,
            "id": self.id,
            "kind": self.kind.value,
            "title": self.title,
            "verdict": self.verdict.value,
            "figures": dict(self.figures),
            "checks": [{"name": c.name, "verdict": c.verdict.value, "detail": c.detail}
                       for c in self.checks],
            "tables": [{"title": t.title, "columns": list(t.columns), "rows": [list(r) for r in t.rows]}
                       for t in self.tables],
            "artefacts": [_fp_json(a, caption=True) for a in self.artefacts],
            "about": {role: _fp_json(fp) for role, fp in self.about.items()},
            "run": {
                "command": list(self.run.command),
                "versions": {"cageverify": self.run.cageverify, "python": self.run.python,
                             "packages": dict(self.run.packages)},
                "code": {"commit": self.run.code.commit, "dirty": self.run.code.dirty,
                         "date": self.run.code.date},
            },
            "recheck": list(self.recheck),
            "created": self.created,
            "budgets": _json_value(self.budgets, "budgets"),
            "reproducible": self.reproducible,
        }


def _fp_json(fp: Fingerprint, caption: bool = False) -> dict[str, Any]:
    out: dict[str, Any] = {"path": fp.path, "sha256": fp.sha256}
    if caption and fp.caption:
        out["caption"] = fp.caption
    if fp.lists:
        out["lists"] = True
    return out


def _json_value(value: object, name: str, source: str | None = None) -> Any:
    """A plain JSON value (object, list, string, finite number, boolean, null), copied;
    anything else is an EvidenceError naming ``name``."""
    if value is None or isinstance(value, bool | str):
        return value
    if isinstance(value, numbers.Integral):
        return int(value)
    if isinstance(value, numbers.Real):
        f = float(value)
        if not math.isfinite(f):
            raise EvidenceError(source, name, f"not a finite number: {value}")
        return f
    if isinstance(value, Mapping):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise EvidenceError(source, name, f"keys must be strings, not {type(k).__name__}")
            out[k] = _json_value(v, f"{name}.{k}", source)
        return out
    if isinstance(value, list | tuple):
        return [_json_value(v, f"{name}[{i}]", source) for i, v in enumerate(value)]
    raise EvidenceError(source, name, f"not a JSON value: {type(value).__name__}")


@dataclass(frozen=True)
class Change:
    """A fingerprinted file whose hash is not the recorded one (``current`` None: absent)."""

    role: str  # "artefact", "listed" (a file of a digest list) or the 'about' role
    path: str
    recorded: str
    current: str | None
    listed_in: str = ""  # role "listed": the digest list naming the file

    def describe(self) -> str:
        if self.role == "listed":
            what = "absent" if self.current is None else f"changed: sha256 {self.recorded[:12]} -> {self.current[:12]}"
            return f"{self.path} (listed in {self.listed_in}) {what}"
        if self.current is None:
            return f"{self.role} {self.path} is absent (recorded sha256 {self.recorded[:12]})"
        return (f"{self.role} {self.path} changed: sha256 {self.recorded[:12]} -> "
                f"{self.current[:12]}")


@dataclass(frozen=True)
class Status:
    """A record's standing, recomputed from the files now under the root."""

    id: str
    state: State
    reasons: tuple[str, ...] = ()
    changes: tuple[Change, ...] = ()
    verdict: Verdict | None = None  # None: no record
    notes: tuple[str, ...] = ()  # what was not checked and why (never shown as a reason)

    @property
    def current(self) -> bool:
        """The record still describes the files (whatever its verdict)."""
        return self.state not in (State.STALE, State.MISSING)

    def reason(self) -> str:
        return "; ".join(self.reasons)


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
        dirnames[:] = sorted(d for d in dirnames if d not in _SKIP_NAMES)
        for name in filenames:
            if name in _SKIP_NAMES or name.endswith(_SKIP_SUFFIXES):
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


# ------------------------------------------------------------------ the code version


def _git_dir(start: Path) -> tuple[Path, Path] | None:
    """(the git folder, the working tree) of the repository holding ``start``."""
    for d in (start, *start.parents):
        dot = d / ".git"
        if dot.is_dir():
            return dot, d
        if dot.is_file():  # a worktree or submodule: "gitdir: PATH"
            text = dot.read_text(encoding="utf-8", errors="replace").strip()
            if text.startswith("gitdir:"):
                g = Path(text.removeprefix("gitdir:").strip())
                return (g if g.is_absolute() else (d / g).resolve()), d
            return None
    return None


def _common_dir(git_dir: Path) -> Path:
    cd = git_dir / "commondir"
    if cd.is_file():
        p = Path(cd.read_text(encoding="utf-8").strip())
        return p if p.is_absolute() else (git_dir / p).resolve()
    return git_dir


def _resolve_ref(git_dir: Path, ref: str, depth: int = 0) -> str | None:
    if depth > 8:
        return None
    for base in (git_dir, _common_dir(git_dir)):
        f = base / ref
        if f.is_file():
            text = f.read_text(encoding="utf-8", errors="replace").strip()
            if text.startswith("ref:"):
                return _resolve_ref(git_dir, text.removeprefix("ref:").strip(), depth + 1)
            return text if re.fullmatch(r"[0-9a-f]{40}|[0-9a-f]{64}", text) else None
    packed = _common_dir(git_dir) / "packed-refs"
    if packed.is_file():
        for line in packed.read_text(encoding="utf-8", errors="replace").splitlines():
            parts = line.split()
            if len(parts) == 2 and parts[1] == ref and not line.startswith(("#", "^")):
                return parts[0]
    return None


_OBJ_TYPES = {1: "commit", 2: "tree", 3: "blob", 4: "tag"}


class _Objects:
    """Read-only access to a repository's objects: loose files and pack files (index v2,
    deltas resolved), as git stores them after a clone or ``git gc``. Nothing is run."""

    def __init__(self, common: Path, hash_len: int) -> None:
        self.common, self.hash_len = common, hash_len
        self._packs: list[tuple[mmap.mmap, mmap.mmap]] | None = None  # (index, pack), mapped read-only
        self._memo: dict[str, tuple[str, bytes] | None] = {}

    def _pack_list(self) -> list[tuple[mmap.mmap, mmap.mmap]]:
        if self._packs is None:
            self._packs = []
            pack_dir = self.common / "objects" / "pack"
            for idx in sorted(pack_dir.glob("*.idx")) if pack_dir.is_dir() else []:
                pack = idx.with_suffix(".pack")
                if pack.is_file() and idx.stat().st_size and pack.stat().st_size:
                    with idx.open("rb") as fi, pack.open("rb") as fp:
                        self._packs.append((mmap.mmap(fi.fileno(), 0, access=mmap.ACCESS_READ),
                                            mmap.mmap(fp.fileno(), 0, access=mmap.ACCESS_READ)))
        return self._packs

    def read(self, sha: str) -> tuple[str, bytes] | None:
        """(type, body) of an object; None when it is absent or unreadable."""
        if sha not in self._memo:
            self._memo[sha] = self._loose(sha) or self._packed(sha)
        return self._memo[sha]

    def _loose(self, sha: str) -> tuple[str, bytes] | None:
        p = self.common / "objects" / sha[:2] / sha[2:]
        if not p.is_file():
            return None
        try:
            raw = zlib.decompress(p.read_bytes())
        except zlib.error:
            return None
        header, _, body = raw.partition(b"\0")
        kind, _, _ = header.partition(b" ")
        return kind.decode("ascii", "replace"), body

    def _offset(self, idx: mmap.mmap, sha: bytes) -> int | None:
        """The object's offset in the pack, from a version-2 index (binary search)."""
        if idx[:4] != b"\377tOc" or struct.unpack(">I", idx[4:8])[0] != 2:
            return None
        hl = self.hash_len
        fan = 8
        lo = struct.unpack(">I", idx[fan + 4 * (sha[0] - 1):fan + 4 * sha[0]])[0] if sha[0] else 0
        hi = struct.unpack(">I", idx[fan + 4 * sha[0]:fan + 4 * sha[0] + 4])[0]
        count = struct.unpack(">I", idx[fan + 4 * 255:fan + 1024])[0]
        names = fan + 1024
        while lo < hi:
            mid = (lo + hi) // 2
            name = idx[names + mid * hl:names + (mid + 1) * hl]
            if name == sha:
                offs = names + count * hl + count * 4
                off = struct.unpack(">I", idx[offs + 4 * mid:offs + 4 * mid + 4])[0]
                if off & 0x80000000:
                    big = offs + 4 * count + 8 * (off & 0x7FFFFFFF)
                    off = struct.unpack(">Q", idx[big:big + 8])[0]
                return int(off)
            if name < sha:
                lo = mid + 1
            else:
                hi = mid
        return None

    def _packed(self, sha: str) -> tuple[str, bytes] | None:
        key = bytes.fromhex(sha)
        for idx, pack in self._pack_list():
            off = self._offset(idx, key)
            if off is not None:
                return self._entry(pack, off, 0)
        return None

    def _entry(self, pack: mmap.mmap, off: int, depth: int) -> tuple[str, bytes] | None:
        if depth > 64:
            return None
        c = pack[off]
        kind = (c >> 4) & 7
        pos = off + 1
        while c & 0x80:  # the size: not needed, zlib knows where the data ends
            c = pack[pos]
            pos += 1
        if kind in _OBJ_TYPES:
            data = _inflate(pack, pos)
            return None if data is None else (_OBJ_TYPES[kind], data)
        base: tuple[str, bytes] | None
        if kind == 6:  # OFS_DELTA: the base lies a (git-varint) distance before this entry
            c = pack[pos]
            pos += 1
            dist = c & 0x7F
            while c & 0x80:
                c = pack[pos]
                pos += 1
                dist = ((dist + 1) << 7) | (c & 0x7F)
            base = self._entry(pack, off - dist, depth + 1)
        elif kind == 7:  # REF_DELTA: the base named by its id
            base = self.read(pack[pos:pos + self.hash_len].hex())
            pos += self.hash_len
        else:
            return None
        delta = _inflate(pack, pos)
        if base is None or delta is None:
            return None
        out = _apply_delta(base[1], delta)
        return None if out is None else (base[0], out)


def _inflate(data: mmap.mmap, pos: int) -> bytes | None:
    d = zlib.decompressobj()
    out = []
    try:
        while not d.eof and pos < len(data):
            out.append(d.decompress(data[pos:pos + 65536]))
            pos += 65536
    except zlib.error:
        return None
    return b"".join(out) if d.eof else None


def _varint(data: bytes, pos: int) -> tuple[int, int]:
    n = shift = 0
    while True:
        c = data[pos]
        pos += 1
        n |= (c & 0x7F) << shift
        shift += 7
        if not c & 0x80:
            return n, pos


def _apply_delta(base: bytes, delta: bytes) -> bytes | None:
    """git's delta format: source and target sizes, then copy and insert instructions."""
    src, pos = _varint(delta, 0)
    size, pos = _varint(delta, pos)
    if src != len(base):
        return None
    out = bytearray()
    while pos < len(delta):
        op = delta[pos]
        pos += 1
        if op & 0x80:
            offset = length = 0
            for i in range(4):
                if op & (1 << i):
                    offset |= delta[pos] << (8 * i)
                    pos += 1
            for i in range(3):
                if op & (1 << (4 + i)):
                    length |= delta[pos] << (8 * i)
                    pos += 1
            length = length or 0x10000
            out += base[offset:offset + length]
        elif op:
            out += delta[pos:pos + op]
            pos += op
        else:
            return None
    return bytes(out) if len(out) == size else None


def _commit_date(body: bytes) -> str | None:
    """The committer date of a commit object, ISO 8601 in the committer's own offset."""
    for line in body.split(b"\n\n", 1)[0].split(b"\n"):
        if line.startswith(b"committer "):
            m = re.search(rb" (\d+) ([+-])(\d\d)(\d\d)$", line)
            if m is None:
                return None
            offset = (int(m[3]) * 60 + int(m[4])) * (-1 if m[2] == b"-" else 1)
            tz = datetime.timezone(datetime.timedelta(minutes=offset))
            return datetime.datetime.fromtimestamp(int(m[1]), tz).isoformat()
    return None


def _head_tree(objects: _Objects, commit: str) -> dict[str, tuple[int, str]] | None:
    """path -> (mode, sha) of every file of ``commit``'s tree; None if not readable."""
    obj = objects.read(commit)
    if obj is None or obj[0] != "commit":
        return None
    first = obj[1].split(b"\n", 1)[0]
    if not first.startswith(b"tree "):
        return None
    out: dict[str, tuple[int, str]] = {}

    def walk(tree_sha: str, prefix: str) -> bool:
        t = objects.read(tree_sha)
        if t is None or t[0] != "tree":
            return False
        body, i = t[1], 0
        hlen = len(commit) // 2
        while i < len(body):
            sp = body.index(b" ", i)
            nul = body.index(b"\0", sp)
            mode = int(body[i:sp], 8)
            name = body[sp + 1:nul].decode("utf-8", "surrogateescape")
            sha = body[nul + 1:nul + 1 + hlen].hex()
            i = nul + 1 + hlen
            if mode == 0o40000:
                if not walk(sha, f"{prefix}{name}/"):
                    return False
            else:
                out[f"{prefix}{name}"] = (mode, sha)
        return True

    return out if walk(first[5:].decode("ascii").strip(), "") else None


@dataclass(frozen=True)
class _IndexEntry:
    path: str
    mode: int
    sha: str
    size: int
    mtime_ns: int
    stage: int
    skip_worktree: bool


def _read_index(path: Path, hash_len: int) -> tuple[list[_IndexEntry], int] | None:
    """The entries of a git index (versions 2 to 4) and the index file's mtime."""
    data = path.read_bytes()
    if len(data) < 12 or data[:4] != b"DIRC":
        return None
    version, count = struct.unpack(">II", data[4:12])
    if version not in (2, 3, 4):
        return None
    entries: list[_IndexEntry] = []
    i, prev = 12, b""
    for _ in range(count):
        start = i
        (_cs, _cn, ms, mn, _dev, _ino, mode, _uid, _gid, size) = struct.unpack(">10I", data[i:i + 40])
        i += 40
        sha = data[i:i + hash_len].hex()
        i += hash_len
        (flags,) = struct.unpack(">H", data[i:i + 2])
        i += 2
        skip = False
        if version >= 3 and flags & 0x4000:
            (ext,) = struct.unpack(">H", data[i:i + 2])
            i += 2
            skip = bool(ext & 0x4000)
        if version == 4:
            b = data[i]  # git's offset varint (varint.c): bytes of the previous path to drop
            i += 1
            strip = b & 0x7F
            while b & 0x80:
                b = data[i]
                i += 1
                strip = ((strip + 1) << 7) | (b & 0x7F)
            nul = data.index(b"\0", i)
            name = prev[:len(prev) - strip] + data[i:nul]
            i = nul + 1
        else:
            nul = data.index(b"\0", i)
            name = data[i:nul]
            i = start + ((nul - start) // 8 + 1) * 8  # 1 to 8 NULs pad the entry to 8 bytes
        prev = name
        entries.append(_IndexEntry(name.decode("utf-8", "surrogateescape"), mode, sha, size,
                                   ms * 1_000_000_000 + mn, (flags >> 12) & 0x3, skip))
    return entries, path.stat().st_mtime_ns


def _blob_sha(path: Path, hash_len: int) -> str:
    data = os.readlink(path).encode() if path.is_symlink() else path.read_bytes()
    h = hashlib.sha1() if hash_len == 20 else hashlib.sha256()
    h.update(b"blob %d\0" % len(data))
    h.update(data)
    return h.hexdigest()


def _ignored(path: str, ignore: frozenset[str]) -> bool:
    """``path`` is one of ``ignore`` or lies in a folder of it."""
    return any(path == x or path.startswith(f"{x}/") for x in ignore)


def _worktree_dirty(work: Path, entries: list[_IndexEntry], index_mtime_ns: int,
                    hash_len: int, ignore: frozenset[str] = frozenset()) -> bool:
    for e in entries:
        if ignore and _ignored(e.path, ignore):
            continue
        if e.stage != 0:
            return True  # an unresolved merge
        if e.skip_worktree or e.mode == 0o160000:  # sparse checkout, submodule
            continue
        p = work / e.path
        try:
            st = p.lstat()
        except OSError:
            return True
        if (e.mode & 0o170000) == 0o120000:
            if not stat.S_ISLNK(st.st_mode):
                return True
        elif not stat.S_ISREG(st.st_mode) or bool(st.st_mode & 0o100) != bool(e.mode & 0o100):
            return True  # not a file any more, or its executable bit changed
        # git's own fast path; a file touched at or after the index was written is "racy"
        if st.st_size == e.size and st.st_mtime_ns == e.mtime_ns and st.st_mtime_ns < index_mtime_ns:
            continue
        if _blob_sha(p, hash_len) != e.sha:
            return True
    return False


def code_version(root: str | Path, *, ignore: Iterable[str] = ()) -> CodeVersion:
    """The git commit of the working tree holding ``root``, its date, and whether the tree is dirty.

    Read from the files under ``.git`` only (loose objects and pack files); nothing
    is run and nothing written. ``dirty`` means a tracked file differs from the
    commit (staged or not), a tracked file is missing, or a merge is unresolved;
    untracked files do not count (as in ``git describe --dirty``), nor do the
    paths in ``ignore`` (relative to the working tree, ``/`` separators; a folder
    covers everything in it): the outputs of an evidence run, which rewrites them.
    ``commit`` is ``"unknown"`` outside a repository; ``dirty`` is None when the
    objects needed cannot be read; ``date`` is the commit's committer date
    (ISO 8601), None when it cannot be read.
    """
    try:
        found = _git_dir(Path(root).resolve())
        if found is None:
            return CodeVersion()
        git, work = found
        head = (git / "HEAD").read_text(encoding="utf-8", errors="replace").strip()
        commit = (_resolve_ref(git, head.removeprefix("ref:").strip()) if head.startswith("ref:")
                  else head)
        if not commit or not re.fullmatch(r"[0-9a-f]{40}|[0-9a-f]{64}", commit):
            return CodeVersion()
        hash_len = len(commit) // 2
        objects = _Objects(_common_dir(git), hash_len)
        obj = objects.read(commit)
        date = _commit_date(obj[1]) if obj is not None and obj[0] == "commit" else None
        below = Path(root).resolve().relative_to(work)  # ignore is relative to root
        skip = frozenset(_norm_rel((below / x).as_posix()) for x in ignore)
        index = git / "index"
        if not index.is_file():
            return CodeVersion(commit, None, date)
        read = _read_index(index, hash_len)
        if read is None:
            return CodeVersion(commit, None, date)
        entries, index_mtime = read
        if _worktree_dirty(work, entries, index_mtime, hash_len, skip):
            return CodeVersion(commit, True, date)
        tree = _head_tree(objects, commit)
        if tree is None:
            return CodeVersion(commit, None, date)
        staged = {e.path: (e.mode, e.sha) for e in entries
                  if e.mode != 0o160000 and not _ignored(e.path, skip)}
        head_files = {p: v for p, v in tree.items() if v[0] != 0o160000 and not _ignored(p, skip)}
        return CodeVersion(commit, staged != head_files, date)
    except (OSError, ValueError, IndexError, struct.error):
        return CodeVersion()


def _norm_rel(path: str) -> str:
    return Path(path).as_posix().strip("/")


# ------------------------------------------------------------------ making records


def _rel(path: str | Path, root: Path, what: str) -> tuple[str, Path]:
    p = Path(path)
    full = (p if p.is_absolute() else root / p).resolve()
    try:
        rel = full.relative_to(root.resolve())
    except ValueError:
        raise EvidenceError(str(path), what, f"not inside the root {root}") from None
    if not full.exists():
        raise EvidenceError(str(path), what, "does not exist: cannot fingerprint it")
    return rel.as_posix(), full


def _figure(name: str, value: object, source: str | None = None) -> Figure:
    if isinstance(value, bool | str):
        return value
    if isinstance(value, numbers.Integral):  # numpy integers too
        return int(value)
    if isinstance(value, numbers.Real):
        f = float(value)
        if not math.isfinite(f):
            raise EvidenceError(source, f"figures.{name}", f"not a finite number: {value}")
        return f
    raise EvidenceError(source, f"figures.{name}",
                        f"must be a number or a string, not {type(value).__name__}")


def packages_versions(names: Iterable[str] = DEFAULT_PACKAGES) -> dict[str, str]:
    """Installed versions of ``names`` (those not installed are left out)."""
    out: dict[str, str] = {}
    for n in names:
        try:
            out[n] = metadata.version(n)
        except metadata.PackageNotFoundError:
            continue
    return out


def make(*, id: str, kind: Kind | str, command: Sequence[str], verdict: Verdict | str,
         root: str | Path, figures: Mapping[str, object] | None = None,
         checks: Sequence[Check] = (), tables: Sequence[Table] = (),
         artefacts: Sequence[str | Path] = (), captions: Mapping[str, str] | None = None,
         about: Mapping[str, str | Path] | None = None, recheck: Sequence[str] | None = None,
         title: str = "", created: str | None = None,
         packages: Iterable[str] = DEFAULT_PACKAGES, code: CodeVersion | None = None,
         digest_lists: Sequence[str | Path] = (), budgets: Mapping[str, object] | None = None,
         reproducible: bool = True, outputs: Iterable[str] = ()) -> Evidence:
    """Make a record, hashing every artefact and 'about' file now.

    Paths may be absolute or relative to ``root`` and must lie inside it; they are
    stored relative to it. ``captions`` maps an artefact path (as given) to the
    caption of its figure in the report; ``digest_lists`` names the artefacts that
    are digest lists (:func:`write_digests`). ``recheck`` defaults to ``command``.
    ``budgets`` are the work budgets the run used (a JSON object), ``reproducible``
    False when a wall-clock guard cut a verdict short. ``code`` defaults to
    :func:`code_version` of ``root``, where the artefacts and ``outputs`` (paths
    relative to the root that evidence runs rewrite) do not make the tree dirty.
    """
    root_p = Path(root)
    if not _ID_RE.match(id):
        raise EvidenceError(None, "id", f"{id!r} is not an evidence id (EV-<letters, digits, . _ ->)")
    try:
        kind_v = kind if isinstance(kind, Kind) else Kind(kind)
    except ValueError:
        raise EvidenceError(None, "kind", f"unknown kind {kind!r} "
                            f"(known: {', '.join(k.value for k in Kind)})") from None
    try:
        verdict_v = verdict if isinstance(verdict, Verdict) else Verdict(verdict)
    except ValueError:
        raise EvidenceError(None, "verdict", f"{verdict!r} is not pass, fail or inconclusive") from None
    captions = dict(captions or {})
    lists = {_rel(x, root_p, "digest_lists")[0] for x in digest_lists}
    arts: list[Fingerprint] = []
    for a in artefacts:
        rel, full = _rel(a, root_p, "artefacts")
        if rel in lists:
            read_digests(full)  # a digest list that cannot be read is refused now, not at report time
        arts.append(Fingerprint(rel, sha256_path(full),
                                captions.get(str(a), captions.get(rel, "")), rel in lists))
    unlisted = sorted(lists - {a.path for a in arts})
    if unlisted:
        raise EvidenceError(unlisted[0], "digest_lists", "not one of the artefacts")
    budgets_v = _json_value(dict(budgets or {}), "budgets")
    abouts: dict[str, Fingerprint] = {}
    for role, p in sorted((about or {}).items()):
        if not role:
            raise EvidenceError(None, "about", "a role must be a non-empty name")
        rel, full = _rel(p, root_p, f"about.{role}")
        abouts[role] = Fingerprint(rel, sha256_path(full))
    figs = {str(k): _figure(str(k), v) for k, v in sorted((figures or {}).items())}
    return Evidence(
        id=id, kind=kind_v, verdict=verdict_v, title=title, figures=figs,
        checks=tuple(checks), tables=tuple(tables), artefacts=tuple(arts), about=abouts,
        run=Run(tuple(command), __version__, platform.python_version(),
                packages_versions(packages),
                code if code is not None else code_version(root_p, ignore=[*outputs, *(a.path for a in arts)])),
        recheck=tuple(recheck if recheck is not None else command), created=created, budgets=budgets_v,
        reproducible=bool(reproducible))


def dumps(evidence: Evidence) -> str:
    """The record's canonical JSON text (sorted keys, two-space indent, final newline)."""
    return json.dumps(evidence.to_json(), sort_keys=True, indent=2, ensure_ascii=False,
                      allow_nan=False) + "\n"


def write(path: str | Path, evidence: Evidence) -> Path:
    """Write the record atomically to ``path``."""
    atomic_write_text(path, dumps(evidence))
    return Path(path)


def record_path(evidence_dir: str | Path, evidence_id: str) -> Path:
    """Where a record lives in an evidence folder: ``<dir>/<id>.json``."""
    return Path(evidence_dir) / f"{evidence_id}.json"


def write_to(evidence_dir: str | Path, evidence: Evidence) -> Path:
    """Write the record into an evidence folder under its id."""
    return write(record_path(evidence_dir, evidence.id), evidence)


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
        rel, full = _rel(f, root_p, "files")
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
        assert sha is not None  # _rel checked that it exists
        rows.append({"path": rel, "sha256": sha, **_json_value(extra, f"details[{rel}]")})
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
    r = _Reader(str(p))
    if not isinstance(doc, dict) or doc.get("kind") != DIGESTS_KIND:
        raise r.fail("kind", f"not a digest list (kind {DIGESTS_KIND!r} expected)")
    if doc.get("schema") != 1:
        raise r.fail("schema", f"unsupported schema {doc.get('schema')!r} (this cageverify reads 1)")
    rows = doc.get("files")
    if not isinstance(rows, list):
        raise r.fail("files", f"must be a list, not {_jtype(rows)}")
    out = []
    for i, row in enumerate(rows):
        if not isinstance(row, dict):
            raise r.fail(f"files[{i}]", f"must be an object, not {_jtype(row)}")
        for k in ("path", "sha256"):
            if k not in row:
                raise r.fail(f"files[{i}].{k}", "missing")
        out.append((r.relpath(row["path"], f"files[{i}].path"), r.sha(row["sha256"], f"files[{i}].sha256")))
    return out


# ------------------------------------------------------------------ loading records


class _Reader:
    """Typed access to a JSON object, every problem an :class:`EvidenceError` naming the field."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, fieldname: str | None, problem: str) -> EvidenceError:
        return EvidenceError(self.source, fieldname, problem)

    def obj(self, value: object, name: str, required: set[str], optional: set[str]) -> dict[str, Any]:
        if not isinstance(value, dict):
            raise self.fail(name or None, f"must be an object, not {_jtype(value)}")
        missing = sorted(required - value.keys())
        if missing:
            raise self.fail(_join(name, missing[0]), "missing")
        unknown = sorted(value.keys() - required - optional)
        if unknown:
            raise self.fail(_join(name, unknown[0]), "unknown key (allowed: "
                            f"{', '.join(sorted(required | optional))})")
        return value

    def str_(self, value: object, name: str, *, empty: bool = True) -> str:
        if not isinstance(value, str):
            raise self.fail(name, f"must be a string, not {_jtype(value)}")
        if not empty and not value:
            raise self.fail(name, "must not be empty")
        return value

    def argv(self, value: object, name: str) -> tuple[str, ...]:
        if not isinstance(value, list):
            raise self.fail(name, f"must be a list of strings, not {_jtype(value)}")
        return tuple(self.str_(v, f"{name}[{i}]") for i, v in enumerate(value))

    def sha(self, value: object, name: str) -> str:
        s = self.str_(value, name)
        if not _SHA_RE.match(s):
            raise self.fail(name, f"{s!r} is not a SHA-256 (64 lower-case hex digits)")
        return s

    def relpath(self, value: object, name: str) -> str:
        s = self.str_(value, name, empty=False)
        p = Path(s)
        if p.is_absolute() or "\\" in s or ".." in p.parts:
            raise self.fail(name, f"{s!r} must be a relative path inside the root, with / separators")
        return s

    def fingerprint(self, value: object, name: str, caption: bool = False) -> Fingerprint:
        d = self.obj(value, name, {"path", "sha256"}, {"caption", "lists"} if caption else set())
        lists = d.get("lists", False)
        if not isinstance(lists, bool):
            raise self.fail(f"{name}.lists", f"must be true or false, not {_jtype(lists)}")
        return Fingerprint(self.relpath(d["path"], f"{name}.path"), self.sha(d["sha256"], f"{name}.sha256"),
                           self.str_(d.get("caption", ""), f"{name}.caption"), lists)

    def figure(self, value: object, name: str) -> Figure:
        if isinstance(value, bool | int | str):
            return value
        if isinstance(value, float) and math.isfinite(value):
            return value
        raise self.fail(name, f"must be a number or a string, not {_jtype(value)}")

    def enum(self, cls: type[Kind] | type[Verdict], value: object, name: str) -> Any:
        s = self.str_(value, name)
        try:
            return cls(s)
        except ValueError:
            raise self.fail(name, f"{s!r} is not one of {', '.join(m.value for m in cls)}") from None


def _jtype(value: object) -> str:
    return {dict: "an object", list: "a list", str: "a string", bool: "a boolean",
            int: "a number", float: "a number", type(None): "null"}.get(type(value), type(value).__name__)


def _join(prefix: str, name: str) -> str:
    return f"{prefix}.{name}" if prefix else name


_TOP_REQUIRED = {"schema", "id", "kind", "verdict", "run", "artefacts", "about", "recheck"}
_TOP_OPTIONAL = {"title", "figures", "checks", "tables", "created", "budgets", "reproducible"}


def parse(doc: object, source: str) -> Evidence:
    """A record from its decoded JSON; ``source`` names it in errors."""
    r = _Reader(source)
    if isinstance(doc, dict) and "schema" in doc and doc["schema"] != SCHEMA:
        raise r.fail("schema", f"unsupported schema {doc['schema']!r} (this cageverify reads {SCHEMA})")
    d = r.obj(doc, "", _TOP_REQUIRED, _TOP_OPTIONAL)
    ev_id = r.str_(d["id"], "id")
    if not _ID_RE.match(ev_id):
        raise r.fail("id", f"{ev_id!r} is not an evidence id (EV-<letters, digits, . _ ->)")
    figures_raw = d.get("figures", {})
    if not isinstance(figures_raw, dict):
        raise r.fail("figures", f"must be an object, not {_jtype(figures_raw)}")
    figures = {k: r.figure(v, f"figures.{k}") for k, v in figures_raw.items()}
    checks_raw = d.get("checks", [])
    if not isinstance(checks_raw, list):
        raise r.fail("checks", f"must be a list, not {_jtype(checks_raw)}")
    checks = []
    for i, c in enumerate(checks_raw):
        cd = r.obj(c, f"checks[{i}]", {"name", "verdict"}, {"detail"})
        checks.append(Check(r.str_(cd["name"], f"checks[{i}].name", empty=False),
                            r.enum(Verdict, cd["verdict"], f"checks[{i}].verdict"),
                            r.str_(cd.get("detail", ""), f"checks[{i}].detail")))
    names = [c.name for c in checks]
    dup = next((n for n in names if names.count(n) > 1), None)
    if dup is not None:
        raise r.fail("checks", f"check {dup!r} appears twice")
    tables_raw = d.get("tables", [])
    if not isinstance(tables_raw, list):
        raise r.fail("tables", f"must be a list, not {_jtype(tables_raw)}")
    tables = []
    for i, t in enumerate(tables_raw):
        td = r.obj(t, f"tables[{i}]", {"title", "columns", "rows"}, set())
        cols = r.argv(td["columns"], f"tables[{i}].columns")
        rows_raw = td["rows"]
        if not isinstance(rows_raw, list):
            raise r.fail(f"tables[{i}].rows", f"must be a list, not {_jtype(rows_raw)}")
        rows = []
        for j, row in enumerate(rows_raw):
            if not isinstance(row, list) or len(row) != len(cols):
                raise r.fail(f"tables[{i}].rows[{j}]", f"must be a list of {len(cols)} values")
            rows.append(tuple(r.figure(v, f"tables[{i}].rows[{j}][{k}]") for k, v in enumerate(row)))
        tables.append(Table(r.str_(td["title"], f"tables[{i}].title"), cols, tuple(rows)))
    arts_raw = d["artefacts"]
    if not isinstance(arts_raw, list):
        raise r.fail("artefacts", f"must be a list, not {_jtype(arts_raw)}")
    arts = tuple(r.fingerprint(a, f"artefacts[{i}]", caption=True) for i, a in enumerate(arts_raw))
    about_raw = d["about"]
    if not isinstance(about_raw, dict):
        raise r.fail("about", f"must be an object, not {_jtype(about_raw)}")
    about = {role: r.fingerprint(fp, f"about.{role}") for role, fp in about_raw.items()}
    run_d = r.obj(d["run"], "run", {"command", "versions", "code"}, set())
    ver = r.obj(run_d["versions"], "run.versions", {"cageverify", "python", "packages"}, set())
    pk = ver["packages"]
    if not isinstance(pk, dict):
        raise r.fail("run.versions.packages", f"must be an object, not {_jtype(pk)}")
    code_d = r.obj(run_d["code"], "run.code", {"commit", "dirty"}, {"date"})
    dirty = code_d["dirty"]
    if dirty is not None and not isinstance(dirty, bool):
        raise r.fail("run.code.dirty", f"must be true, false or null, not {_jtype(dirty)}")
    date = code_d.get("date")
    if date is not None:
        date = r.str_(date, "run.code.date", empty=False)
        try:
            datetime.datetime.fromisoformat(date)
        except ValueError:
            raise r.fail("run.code.date", f"{date!r} is not an ISO 8601 date and time") from None
    created = d.get("created")
    if created is not None:
        created = r.str_(created, "created")
    budgets = d.get("budgets", {})
    if not isinstance(budgets, dict):
        raise r.fail("budgets", f"must be an object, not {_jtype(budgets)}")
    budgets = _json_value(budgets, "budgets", source)
    reproducible = d.get("reproducible", True)
    if not isinstance(reproducible, bool):
        raise r.fail("reproducible", f"must be true or false, not {_jtype(reproducible)}")
    run = Run(r.argv(run_d["command"], "run.command"),
              r.str_(ver["cageverify"], "run.versions.cageverify"),
              r.str_(ver["python"], "run.versions.python"),
              {k: r.str_(v, f"run.versions.packages.{k}") for k, v in pk.items()},
              CodeVersion(r.str_(code_d["commit"], "run.code.commit"), dirty, date))
    return Evidence(id=ev_id, kind=r.enum(Kind, d["kind"], "kind"),
                    verdict=r.enum(Verdict, d["verdict"], "verdict"), run=run,
                    title=r.str_(d.get("title", ""), "title"), figures=figures,
                    checks=tuple(checks), tables=tuple(tables), artefacts=arts, about=about,
                    recheck=r.argv(d["recheck"], "recheck"), created=created, budgets=budgets,
                    reproducible=reproducible)


def load(path: str | Path) -> Evidence:
    """Read a record; a file that is absent, not JSON or not a valid record is an EvidenceError."""
    path = Path(path)
    if not os.path.lexists(path):
        raise EvidenceError(path, None, "no such evidence record")
    try:
        text = read_text(path, None, max_bytes=MAX_RECORD_BYTES)
    except InputError as e:
        raise EvidenceError(path, e.field, e.problem) from None
    try:
        doc = loads_json(text, path)
    except InputError as e:
        raise EvidenceError(path, None, e.problem.replace("not valid JSON", "not JSON", 1)) from None
    return parse(doc, str(path))


def load_dir(evidence_dir: str | Path) -> dict[str, Evidence]:
    """Every record ``<id>.json`` in a folder, by id (an absent folder holds none)."""
    d = Path(evidence_dir)
    if not d.is_dir():
        if d.exists():
            raise EvidenceError(d, None, "not a folder")
        return {}
    out: dict[str, Evidence] = {}
    for p in sorted(d.glob("*.json")):
        ev = load(p)
        if ev.id != p.stem:
            raise EvidenceError(p, "id", f"record id {ev.id!r} does not match its file name "
                                f"(expected {p.stem!r})")
        out[ev.id] = ev
    return out


# ------------------------------------------------------------------ which commands a recheck may run

#: the cageverify commands that write evidence records (their leading words after
#: ``cageverify``): the only commands ``report recheck`` runs from a record, which
#: may come from someone else
RECHECK_COMMANDS: frozenset[tuple[str, ...]] = frozenset({
    ("prove",), ("check-ledger",), ("audit",), ("train",), ("envelope",), ("rss",), ("repair",), ("record",),
    ("evaluate", "naturalistic"), ("evaluate", "adversarial"), ("evaluate", "ncap")})
#: pytest options a ``record`` record's command may pass (none loads a plugin or imports a name)
_PYTEST_FLAGS = frozenset({"-q", "-qq", "-v", "-vv", "-x", "-s", "-ra", "-rA", "--no-header",
                           "--strict-markers", "--lf", "--ff"})
_PYTEST_VALUED = frozenset({"-k", "-m", "-n", "--tb", "--maxfail", "--durations", "--dist",
                            "--hypothesis-profile", "-p"})
#: bounds of a recheck command line
MAX_RECHECK_ARGS = 100_000
MAX_RECHECK_ARG_CHARS = 4096
_REFUSED = "not a cageverify command: refused to run"


def check_recheck(argv: Sequence[str], source: str | Path | None, *, root: str | Path,
                  evidence_dir: str | Path | None = None) -> None:
    """Refuse (an :class:`EvidenceError` naming ``source`` and the ``recheck`` field) a
    recheck command that ``report recheck`` must not run: anything but ``cageverify`` with
    one of :data:`RECHECK_COMMANDS`, an argument that is not a plain string (a NUL, more
    than 4096 characters), or one naming a path outside ``root`` (absolute, ``~``, ``..``).
    A ``cageverify record ... -- CMD`` record may re-run only the checkout's own tests
    (``python -m pytest`` with plain options and paths inside the root) or one of its
    scripts (``python SCRIPT.py ARGS``, the script a file inside the root and outside
    the evidence folder, so a record cannot bring the code it runs)."""
    src = str(source) if source is not None else None
    if not argv:
        raise EvidenceError(src, "recheck", "empty: there is nothing to re-run")
    if len(argv) > MAX_RECHECK_ARGS:
        raise EvidenceError(src, "recheck", f"{len(argv)} arguments (at most {MAX_RECHECK_ARGS}): refused to run")
    for i, a in enumerate(argv):
        if not isinstance(a, str):
            raise EvidenceError(src, f"recheck[{i}]", f"must be a string, not {_jtype(a)}: refused to run")
        if "\0" in a:
            raise EvidenceError(src, f"recheck[{i}]", "holds a NUL character: refused to run")
        if len(a) > MAX_RECHECK_ARG_CHARS:
            raise EvidenceError(src, f"recheck[{i}]", f"{len(a)} characters (at most {MAX_RECHECK_ARG_CHARS}): "
                                "refused to run")
    words = tuple(argv[1:3])
    if argv[0] != "cageverify" or not any(words[:len(c)] == c for c in RECHECK_COMMANDS):
        shown = " ".join(argv[:3])[:120]
        raise EvidenceError(src, "recheck", f"{_REFUSED} ({shown!r}: a record may re-run only `cageverify "
                            f"{'|'.join(sorted(' '.join(c) for c in RECHECK_COMMANDS))}`)")
    for i, a in enumerate(argv):
        _inside_root(a, src, f"recheck[{i}]")
    if argv[1] == "record":
        try:
            sep = argv.index("--")
        except ValueError:
            raise EvidenceError(src, "recheck", "a `cageverify record` command without `--` before the command it "
                                "runs: refused to run") from None
        _check_recorded(list(argv[sep + 1:]), sep + 1, src, Path(root), evidence_dir)


def _inside_root(arg: str, source: str | None, field: str) -> None:
    """Refuse an argument, or a part of one after ``=``, that names a path outside the root."""
    for piece in arg.split("="):
        p = Path(piece)
        if piece.startswith(("/", "~", "\\")) or ".." in p.parts or "\\" in piece:
            raise EvidenceError(source, field, f"{piece[:120]!r} names a path outside the root: refused to run "
                                "(a record names files relative to the root)")


def _check_recorded(cmd: list[str], at: int, source: str | None, root: Path, evidence_dir: str | Path | None
                    ) -> None:
    """The command a ``cageverify record`` record runs: the checkout's tests or one of its scripts."""
    what = ("`cageverify record` re-runs only `python -m pytest [OPTIONS] PATH...` or `python SCRIPT.py ARGS...` "
            "of the checkout")
    refused = f"not the checkout's tests or one of its scripts: refused to run ({' '.join(cmd[:3])[:120]!r}: {what})"
    if len(cmd) < 2 or cmd[0] not in ("python", "python3"):
        raise EvidenceError(source, f"recheck[{at}]", refused)
    if cmd[1:3] == ["-m", "pytest"]:
        args = cmd[3:]
        i = 0
        while i < len(args):
            a, field = args[i], f"recheck[{at + 3 + i}]"
            name, eq, value = a.partition("=")
            if a in _PYTEST_FLAGS:
                i += 1
                continue
            if name in _PYTEST_VALUED:
                if not eq:
                    if i + 1 >= len(args):
                        raise EvidenceError(source, field, f"pytest option {a} without its value: refused to run")
                    value = args[i + 1]
                    i += 1
                if name == "-p" and not value.startswith("no:"):
                    raise EvidenceError(source, field, f"pytest -p {value[:80]!r} loads a plugin: refused to run "
                                        "(only -p no:NAME, which disables one)")
                i += 1
                continue
            if a.startswith("-"):
                raise EvidenceError(source, field, f"pytest option {a[:80]!r} is not one a record may pass: refused "
                                    f"to run (allowed: {', '.join(sorted(_PYTEST_FLAGS | _PYTEST_VALUED))})")
            _checkout_file(a.split("::", 1)[0], source, field, root, evidence_dir, script=False)
            i += 1
        return
    if cmd[1].startswith("-") or not cmd[1].endswith(".py"):
        raise EvidenceError(source, f"recheck[{at + 1}]", refused)
    _checkout_file(cmd[1], source, f"recheck[{at + 1}]", root, evidence_dir, script=True)


def _checkout_file(path: str, source: str | None, field: str, root: Path, evidence_dir: str | Path | None, *,
                   script: bool) -> None:
    """A test path or script a record re-runs: inside the root, and not in the evidence folder."""
    full = (root / path).resolve()
    if not full.is_relative_to(root.resolve()):
        raise EvidenceError(source, field, f"{path[:120]!r} lies outside the root (through a link): refused to run")
    if evidence_dir is not None and full.is_relative_to(Path(evidence_dir).resolve()):
        raise EvidenceError(source, field, f"{path[:120]!r} lies in the evidence folder: refused to run (a record "
                            "runs the checkout's code, never code that came with the evidence)")
    if script and not full.is_file():
        raise EvidenceError(source, field, f"{path[:120]!r} is not a script of the checkout: refused to run")


# ------------------------------------------------------------------ status at report time


def missing(evidence_id: str, reason: str = "no evidence record") -> Status:
    """The status of an evidence id that has no record."""
    return Status(evidence_id, State.MISSING, (reason,))


def status(evidence: Evidence, root: str | Path, *, hasher: Hasher | None = None) -> Status:
    """Recompute a record's standing from the files now under ``root``.

    missing: an artefact or an 'about' file is gone; stale: one's hash changed
    (each named with old and new hash); otherwise the recorded verdict decides:
    pass -> supported, fail -> failed (with the counterexample or reason if the
    record gives one), inconclusive -> inconclusive.
    """
    h = hasher or Hasher()
    root_p = Path(root)
    changes: list[Change] = []
    unreadable: list[str] = []
    notes: list[str] = []
    for a in evidence.artefacts:
        cur = h(root_p / a.path)
        if cur != a.sha256:
            changes.append(Change("artefact", a.path, a.sha256, cur))
        elif a.lists:
            try:
                listed = read_digests(root_p / a.path)
            except EvidenceError as e:
                unreadable.append(f"digest list {a.path} cannot be read: {e.problem}")
                continue
            absent = 0
            for path, sha in listed:
                now = h(root_p / path)
                if now is None:
                    absent += 1
                elif now != sha:
                    changes.append(Change("listed", path, sha, now, a.path))
            if absent:
                notes.append(f"{absent} of {len(listed)} files listed in {a.path} are not present "
                             "(not kept in the repository; each is checked against its digest when "
                             "regenerated)")
    for role, fp in evidence.about.items():
        cur = h(root_p / fp.path)
        if cur != fp.sha256:
            changes.append(Change(role, fp.path, fp.sha256, cur))
    if changes or unreadable:
        gone = unreadable or any(c.current is None and c.role != "listed" for c in changes)
        state = State.MISSING if gone else State.STALE
        return Status(evidence.id, state, (*unreadable, *(c.describe() for c in changes)), tuple(changes),
                      evidence.verdict, tuple(notes))
    if evidence.verdict is Verdict.PASS:
        return Status(evidence.id, State.SUPPORTED, (), (), evidence.verdict, tuple(notes))
    detail = evidence.failure_detail()
    state = State.FAILED if evidence.verdict is Verdict.FAIL else State.INCONCLUSIVE
    reason = f"verdict {evidence.verdict.value}" + (f": {detail}" if detail else "")
    return Status(evidence.id, state, (reason,), (), evidence.verdict, tuple(notes))
