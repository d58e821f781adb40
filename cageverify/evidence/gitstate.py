"""The code version a record names (commit, its date, whether the tree was clean), read
from the files of ``.git`` without running git.
"""

from __future__ import annotations

import datetime
import hashlib
import mmap
import os
import re
import stat
import struct
import zlib
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from cageverify.evidence.schema import CodeVersion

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
            dist, pos = _offset_varint(pack, pos)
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


def _offset_varint(data: bytes | mmap.mmap, pos: int) -> tuple[int, int]:
    """git's offset varint (varint.c: an OFS_DELTA's distance, an index v4 path's prefix to
    drop) at ``pos``: (its value, the position after it)."""
    c = data[pos]
    pos += 1
    n = c & 0x7F
    while c & 0x80:
        c = data[pos]
        pos += 1
        n = ((n + 1) << 7) | (c & 0x7F)
    return n, pos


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
            strip, i = _offset_varint(data, i)  # bytes of the previous path to drop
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
