"""File I/O of untrusted input and of results.

Reading: every file is someone else's, so a reader here refuses what is not a regular
file before opening it, reads at most a stated size, bounds the nesting of JSON and TOML
and the digits and exponent of numbers, and names the file and the field in one
:class:`~cageverify.errors.InputError`. Writing: atomic (a reader never sees half a
file, a crash never leaves one).
"""

from __future__ import annotations

import contextlib
import fcntl
import functools
import hashlib
import json
import math
import os
import re
import shutil
import stat
import tempfile
import tomllib
from collections.abc import Callable, Iterator
from fractions import Fraction
from pathlib import Path
from typing import Any

from cageverify.errors import InputError

_UMASK = os.umask(0)
os.umask(_UMASK)


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write to a temporary file beside ``path``, fsync, then rename over it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; give the file the usual mode
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


@functools.cache
def package_digest(exclude: tuple[str, ...] = ()) -> str:
    """SHA-256 of cageverify's own source (``*.py`` and bundled ``*.toml``), leaving out the
    paths under the package that start with one of ``exclude``: a cached result of other
    code is never reused."""
    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for p in sorted([*root.rglob("*.py"), *root.rglob("*.toml")]):
        rel = p.relative_to(root).as_posix()
        if rel.startswith(exclude) or "__pycache__" in rel:
            continue
        h.update(rel.encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()


# ---------------------------------------------------------------- reading untrusted files
#
# Every file cageverify reads was made by someone else. A reader here never blocks (a FIFO
# or a device where a file is expected is refused before it is opened for reading), never
# reads more than it was told to expect, never parses a document nested deeper than a
# person writes, and reports each problem as one InputError naming the file and the field.

#: the default most a reader reads: specs, cards, configs and records are far smaller
MAX_BYTES = 16 * 2**20
#: the deepest nesting of arrays and tables accepted in a JSON or TOML document
MAX_DEPTH = 64
#: the most significant digits and the largest decimal exponent of a number read from text
MAX_DIGITS = 400
MAX_EXPONENT = 400


def _size(n: int) -> str:
    return f"{n / 2**20:.1f} MiB" if n >= 2**20 else f"{n} bytes"


def check_regular_file(path: str | Path, field: str | None = None, *, max_bytes: int | None = MAX_BYTES) -> int:
    """Size of ``path`` if it is a regular file cageverify may read, else an InputError.

    A dangling symbolic link, a folder, a FIFO, a socket or a device, a missing file and
    one larger than ``max_bytes`` are each named as such; nothing is opened."""
    p = Path(path)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        if os.path.lexists(p):
            raise InputError(p, field, "dangling symbolic link (its target does not exist)") from None
        raise InputError(p, field, "no such file") from None
    except (OSError, ValueError) as e:  # ValueError: a NUL in the path
        raise InputError(_shown(p), field, f"cannot read: {getattr(e, 'strerror', None) or e}") from None
    if stat.S_ISDIR(st.st_mode):
        raise InputError(p, field, "is a folder, expected a file")
    if not stat.S_ISREG(st.st_mode):
        raise InputError(p, field, "is not a regular file (a FIFO, socket or device): refused, it could block")
    if max_bytes is not None and st.st_size > max_bytes:
        raise InputError(p, field, f"is {_size(st.st_size)}, more than the {_size(max_bytes)} accepted here")
    return st.st_size


def read_bytes(path: str | Path, field: str | None = None, *, max_bytes: int | None = MAX_BYTES) -> bytes:
    """The bytes of a regular file, at most ``max_bytes`` of them (see :func:`check_regular_file`).

    The file is opened non-blocking and checked again once open, so one swapped for a FIFO
    between the check and the open cannot block the reader either."""
    p = Path(path)
    check_regular_file(p, field, max_bytes=max_bytes)
    try:
        fd = os.open(p, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0))
    except OSError as e:
        raise InputError(p, field, f"cannot read: {e.strerror or e}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise InputError(p, field, "is not a regular file (a FIFO, socket or device): refused, it could block")
        limit = max_bytes if max_bytes is not None else st.st_size
        chunks, got = [], 0
        while True:
            chunk = os.read(fd, min(1 << 20, limit + 1 - got))
            if not chunk:
                break
            chunks.append(chunk)
            got += len(chunk)
            if got > limit:
                raise InputError(p, field, f"is more than the {_size(limit)} accepted here (it grew while read)")
        return b"".join(chunks)
    except OSError as e:
        raise InputError(p, field, f"cannot read: {e.strerror or e}") from None
    finally:
        os.close(fd)


def read_text(path: str | Path, field: str | None = None, *, max_bytes: int | None = MAX_BYTES) -> str:
    """A regular file's UTF-8 text (see :func:`read_bytes`)."""
    return decode_text(read_bytes(path, field, max_bytes=max_bytes), path, field)


def decode_text(data: bytes, source: str | Path, field: str | None = None) -> str:
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise InputError(source, field, f"not UTF-8 text (byte {e.start})") from None


def _shown(p: str | Path) -> str:
    return printable(str(p))


def printable(text: str) -> str:
    """``text`` safe for a terminal and one line: control and formatting characters
    (ESC, NUL, newlines, right-to-left overrides, ...) are shown escaped."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] if c.isascii() else f"\\u{ord(c):04x}"
                   for c in text)


# ---------------------------------------------------------------- JSON and TOML documents


def json_depth(text: str) -> int:
    """The deepest nesting of arrays and objects in JSON text (strings skipped), in one pass."""
    depth = deepest = 0
    in_str = escaped = False
    for c in text:
        if in_str:
            if escaped:
                escaped = False
            elif c == "\\":
                escaped = True
            elif c == '"':
                in_str = False
        elif c == '"':
            in_str = True
        elif c in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif c in "]}":
            depth -= 1
    return deepest


def toml_depth(text: str) -> int:
    """An upper bound on the nesting of arrays and inline tables in TOML text (strings and
    comments skipped; dotted keys and [table] headers do not nest in the parser)."""
    depth = deepest = 0
    i, n = 0, len(text)
    while i < n:
        c = text[i]
        if c == "#":
            j = text.find("\n", i)
            i = n if j < 0 else j
            continue
        if c in "\"'":
            triple = text.startswith(c * 3, i)
            quote = c * 3 if triple else c
            j = i + len(quote)
            while j < n:
                if c == '"' and text[j] == "\\":
                    j += 2
                    continue
                if text.startswith(quote, j):
                    break
                if not triple and text[j] == "\n":
                    break
                j += 1
            i = j + len(quote)
            continue
        if c in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif c in "]}":
            depth = max(0, depth - 1)
        i += 1
    return deepest


def _reject_constant(name: str) -> Any:
    raise ValueError(f"non-finite number {name} is not allowed")


def _bounded_int(text: str) -> int:
    if len(text.lstrip("-")) > MAX_DIGITS:
        raise ValueError(f"an integer of {len(text)} digits (at most {MAX_DIGITS})")
    return int(text)


def _finite_float(text: str) -> float:
    x = float(text)
    if not math.isfinite(x):
        raise ValueError(f"number {text[:40]} overflows a float64")
    return x


def loads_json(text: str, source: str | Path, *, max_depth: int = MAX_DEPTH, allow_nan: bool = False) -> Any:
    """Parse JSON from an untrusted source: bounded nesting, no NaN or Infinity unless
    ``allow_nan``, finite floats, integers of at most MAX_DIGITS digits."""
    if json_depth(text) > max_depth:
        raise InputError(source, None, f"not valid JSON: nested more than {max_depth} levels deep")
    try:
        return json.loads(text, parse_int=_bounded_int,
                          parse_float=float if allow_nan else _finite_float,
                          parse_constant=None if allow_nan else _reject_constant)
    except RecursionError:
        raise InputError(source, None, "not valid JSON: nested too deeply") from None
    except ValueError as e:  # json.JSONDecodeError is a ValueError
        raise InputError(source, None, f"not valid JSON: {e}") from None


def load_json(path: str | Path, *, max_bytes: int | None = MAX_BYTES, max_depth: int = MAX_DEPTH,
              allow_nan: bool = False) -> Any:
    """A JSON document from a file (see :func:`read_bytes` and :func:`loads_json`)."""
    return loads_json(read_text(path, max_bytes=max_bytes), path, max_depth=max_depth, allow_nan=allow_nan)


def loads_toml(text: str, source: str | Path, *, max_depth: int = MAX_DEPTH,
               parse_float: Callable[[str], Any] = float) -> dict[str, Any]:
    """Parse TOML from an untrusted source, with bounded nesting."""
    if toml_depth(text) > max_depth:
        raise InputError(source, None, f"not valid TOML: nested more than {max_depth} levels deep")
    try:
        return tomllib.loads(text, parse_float=parse_float)
    except RecursionError:
        raise InputError(source, None, "not valid TOML: nested too deeply") from None
    except (tomllib.TOMLDecodeError, ValueError) as e:  # ValueError: e.g. an integer of 5,000 digits
        raise InputError(source, None, f"not valid TOML: {e}") from None


def load_toml(path: str | Path, *, max_bytes: int | None = MAX_BYTES, max_depth: int = MAX_DEPTH,
              parse_float: Callable[[str], Any] = float) -> dict[str, Any]:
    """A TOML document from a file (see :func:`read_bytes` and :func:`loads_toml`)."""
    return loads_toml(read_text(path, max_bytes=max_bytes), path, max_depth=max_depth, parse_float=parse_float)


# ---------------------------------------------------------------- numbers written as text

_DECIMAL = re.compile(r"[+-]?(?P<int>\d*)(?:\.(?P<frac>\d*))?(?:[eE](?P<exp>[+-]?\d+))?")


def check_decimal_size(text: str, source: str | Path | None, field: str | None) -> None:
    """Refuse a decimal literal whose digits or exponent would take unbounded time to make
    exact (``Fraction('1e999999999')`` takes minutes): at most MAX_DIGITS digits and an
    exponent of magnitude at most MAX_EXPONENT. A text that is not a decimal passes."""
    m = _DECIMAL.fullmatch(text.strip().replace("_", ""))
    if not m:
        return
    digits = len(m.group("int") or "") + len(m.group("frac") or "")
    if digits > MAX_DIGITS:
        raise InputError(source, field, f"number with {digits} digits (at most {MAX_DIGITS})")
    exp = m.group("exp")
    if exp is not None and (len(exp.lstrip("+-")) > 6 or abs(int(exp)) > MAX_EXPONENT):
        raise InputError(source, field, f"number {text.strip()[:40]!r} has an exponent beyond ±{MAX_EXPONENT}")


def parse_fraction(text: str, source: str | Path | None, field: str | None) -> Fraction:
    """An exact, finite rational from ``"12.5"``, ``"-3e-2"`` or ``"7/3"`` (bounded digits and
    exponent), else an InputError naming the field."""
    t = text.strip().replace("_", "")
    if "/" in t:
        num, _, den = t.partition("/")
        for part in (num, den):
            if not re.fullmatch(r"\s*[+-]?\d+\s*", part):
                raise InputError(source, field, f"{_shown(text)!r} is not a number")
            check_decimal_size(part, source, field)
        if int(den) == 0:
            raise InputError(source, field, f"fraction {_shown(text)!r} has a zero denominator")
        return Fraction(int(num), int(den))
    if t.lower().lstrip("+-") in {"nan", "inf", "infinity"}:
        raise InputError(source, field, f"non-finite number {_shown(t)} is not allowed")
    m = _DECIMAL.fullmatch(t)
    if not m or not (m.group("int") or m.group("frac")):
        raise InputError(source, field, f"{_shown(text)!r} is not a number")
    check_decimal_size(t, source, field)
    return Fraction(t)


# ---------------------------------------------------------------- names that become paths

_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._+-]{0,127}")


def safe_component(name: object, source: str | Path | None, field: str | None) -> str:
    """``name`` if it can be one path component inside an output folder: letters, digits and
    ``._+-``, starting with a letter or digit, at most 128 characters; never ``..``, a
    separator, a NUL or a control character. Anything else is an InputError."""
    if not isinstance(name, str):
        raise InputError(source, field, f"expected a string, got {type(name).__name__}")
    if not _NAME.fullmatch(name) or name in {".", ".."}:
        raise InputError(source, field, f"{printable(name)[:80]!r} cannot name a file: use letters, digits and "
                                        "._+- (starting with a letter or digit, at most 128 characters)")
    return name


# ---------------------------------------------------------------- output sets

#: the marker of a pending set whose every file was written: it lists the names to move
SET_COMPLETE = "COMPLETE"


@contextlib.contextmanager
def output_set(directory: str | Path, pending_name: str) -> Iterator[Path]:
    """Write several files (or folders) of ``directory`` as a whole or not at all.

    The block writes the new entries into ``directory/pending_name/`` (yielded); when it
    ends without an exception their names are written to a ``COMPLETE`` marker and each is
    moved over its old namesake (a folder replaces the whole old folder). A kill before the
    marker leaves the old set untouched, one after it leaves a move that
    :func:`recover_set` (called first by every write) finishes; an exception in the block
    drops the pending entries. Entries of ``directory`` not in the set are left alone."""
    directory = Path(directory)
    recover_set(directory, pending_name)
    pending = directory / pending_name
    pending.mkdir(parents=True)
    try:
        yield pending
    except BaseException:
        shutil.rmtree(pending, ignore_errors=True)
        raise
    names = sorted(p.name for p in pending.iterdir() if not p.name.startswith("."))
    atomic_write_text(pending / SET_COMPLETE, json.dumps(names) + "\n")
    recover_set(directory, pending_name)


def recover_set(directory: str | Path, pending_name: str) -> None:
    """Bring ``directory`` to a whole set after an interrupted :func:`output_set`: a pending
    set marked complete is moved into place (every step can be redone), one not complete
    (or whose marker is not this module's) is dropped; the old set was never touched."""
    directory = Path(directory)
    pending = directory / pending_name
    if pending.is_symlink() or (pending.exists() and not pending.is_dir()):
        pending.unlink()
        return
    if not pending.is_dir():
        return
    names: Any = None
    marker = pending / SET_COMPLETE
    if not marker.is_symlink():
        try:
            names = json.loads(read_text(marker, max_bytes=2**20))  # a list of names; anything else is not ours
        except (InputError, ValueError):
            names = None
    if not (isinstance(names, list) and all(isinstance(n, str) and _NAME.fullmatch(n) and n != SET_COMPLETE
                                            for n in names)):
        shutil.rmtree(pending)
        return
    for name in names:
        new, target = pending / name, directory / name
        if not (new.exists() or new.is_symlink()):
            continue  # moved before the interruption
        if target.is_dir() and not target.is_symlink():
            old = pending / f".old-{name}"
            if old.exists():
                shutil.rmtree(old)
            os.replace(target, old)
        os.replace(new, target)
    shutil.rmtree(pending)


# ---------------------------------------------------------------- output folders in use

LOCK_NAME = ".cageverify.lock"


_HELD: dict[Path, int] = {}  # folders this process holds the lock of, and how many blocks hold it


@contextlib.contextmanager
def folder_lock(folder: str | Path, option: str | None = None) -> Iterator[None]:
    """Hold an exclusive lock on an output folder for the block: a second cageverify process
    writing into the same folder gets a one-line InputError at once instead of a race.
    The lock is ``fcntl.flock`` on ``folder/.cageverify.lock``, so it dies with its holder.

    Re-entrant within a process (two ``flock`` locks of one process on one file would
    refuse each other), so a command can hold its folder for the whole run around library
    calls that hold it for their part."""
    key = Path(folder).resolve()
    if key in _HELD:
        _HELD[key] += 1
        try:
            yield
        finally:
            _HELD[key] -= 1
        return
    with _flock(folder, option):
        _HELD[key] = 1
        try:
            yield
        finally:
            del _HELD[key]


@contextlib.contextmanager
def _flock(folder: str | Path, option: str | None) -> Iterator[None]:
    d = Path(folder)
    try:
        d.mkdir(parents=True, exist_ok=True)
        fd = os.open(d / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o666 & ~_UMASK)
    except OSError as e:
        raise InputError(d, option, f"cannot use as an output folder: {e.strerror or e}") from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 64, 0).decode("ascii", "replace").strip() or "another process"
            raise InputError(d, option, f"in use by another cageverify run (pid {holder}): "
                                        "wait for it, or choose another folder") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        yield
    finally:
        os.close(fd)


def die_with_parent(parent_pid: int | None = None) -> None:
    """In a worker process: ask Linux to kill it when its parent dies (even by SIGKILL), so no
    worker outlives the command that started it. ``parent_pid`` (``os.getpid()`` of the parent,
    passed to the worker's initializer) closes the race of a parent that died before the
    request took hold. A no-op where prctl is not available.

    Linux sends the signal when the *thread* that forked the worker exits, so start pools
    from the main thread (as cageverify does); with the ``forkserver`` start method the
    parent is the server, so pass ``parent_pid=None`` there."""
    try:
        import ctypes
        import signal

        libc = ctypes.CDLL(None, use_errno=True)
        PR_SET_PDEATHSIG = 1
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
        if parent_pid is not None and os.getppid() != parent_pid:  # died before the prctl took hold
            os._exit(1)
    except (OSError, AttributeError):
        pass
