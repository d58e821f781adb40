"""Hostile and malformed files for every reader, and an in-process runner of the CLI.

A *reader* is a command line with one slot for a file (``{}``) and a way to make a valid
file of its kind. The generic *corruptions* make, from that file, what an attacker or an
accident hands over instead: empty, binary garbage, truncated, nested 100,000 deep, a
200 MB file, a folder, a dangling symbolic link, a FIFO, a path with spaces (which must
work). Each run goes through :func:`cageverify.cli.main` in this process (a subprocess
per case would cost a second of imports each), under a SIGALRM deadline, with the peak
of the process's memory read before and after.
"""

from __future__ import annotations

import os
import random
import resource
import shutil
import signal
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import pytest

#: a case that takes longer than this is a hang (the slowest honest one takes well under it)
DEADLINE_S = 30
HUGE_BYTES = 200 * 10**6


@dataclass(frozen=True)
class Reader:
    """A command reading one file: ``argv`` with ``{}`` where the file goes."""

    name: str
    argv: tuple[str, ...]
    make: Callable[[Path], Path]  # writes a valid file (or folder) under the given folder, returns it
    kind: str  # "toml", "json", "jsonl", "binary", "folder": how deep nesting is written
    #: the exit code the valid file gives (a corrupted one must give 2)
    valid_exit: tuple[int, ...] = (0, 1, 3)
    #: the file the error must name, relative to the slot (a folder reader names a file in it)
    names: str | None = None


@dataclass
class Outcome:
    code: int
    stdout: str
    stderr: str
    seconds: float
    rss_growth_mb: float
    lines: list[str] = field(default_factory=list)


@contextmanager
def deadline(seconds: int) -> Iterator[None]:
    def _raise(signum: int, frame: object) -> None:
        raise TimeoutError(f"no answer within {seconds} s: a hang")

    old = signal.signal(signal.SIGALRM, _raise)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def run_main(argv: list[str], capsys: pytest.CaptureFixture[str], cwd: Path) -> Outcome:
    """``cageverify ARGV`` in this process: its exit code, output, time and memory growth."""
    from cageverify import cli

    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    here = os.getcwd()
    t = time.perf_counter()
    capsys.readouterr()
    try:
        os.chdir(cwd)
        with deadline(DEADLINE_S):
            cli.main(argv)
        code = 0
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else 1
    finally:
        os.chdir(here)
    seconds = time.perf_counter() - t
    got = capsys.readouterr()
    after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    lines = [ln for ln in got.err.splitlines() if ln.strip()]
    return Outcome(code, got.out, got.err, seconds, (after - before) / 1024, lines)


# ---------------------------------------------------------------- corruptions of a valid file


def _deep(kind: str) -> bytes:
    n = 100_000
    if kind == "toml":
        return b"name = " + b"[" * n + b"]" * n + b"\n"
    if kind in ("json", "jsonl"):
        return b"[" * n + b"]" * n + b"\n"
    return b"\x00" * 16 + b"[" * n


def _make_at(path: Path, data: bytes) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return path


def _target(reader: Reader, valid: Path) -> Path:
    """The file inside ``valid`` a corruption replaces (``valid`` itself unless a folder)."""
    return valid / reader.names if reader.names else valid


def corruptions(reader: Reader, tmp: Path) -> Iterator[tuple[str, Path]]:
    """(id, path for the slot) of every generic corruption of ``reader``'s valid input."""
    rng = random.Random(20261216)

    def fresh(tag: str) -> tuple[Path, Path]:
        valid = reader.make(tmp / tag)
        return valid, _target(reader, valid)

    valid, target = fresh("empty")
    target.write_bytes(b"")
    yield "empty", valid

    valid, target = fresh("garbage")
    target.write_bytes(bytes(rng.randrange(256) for _ in range(4096)))
    yield "garbage", valid

    valid, target = fresh("truncated")
    data = target.read_bytes()
    # cut where the file cannot still be a whole document: inside its first string (text),
    # or at its middle (binary and JSON, whose closing bracket is then missing)
    quote = data.find(b'"') if reader.kind == "toml" else -1
    target.write_bytes(data[: quote + 2] if quote >= 0 else data[: max(1, len(data) // 2)])
    yield "truncated", valid

    valid, target = fresh("deep")
    target.write_bytes(_deep(reader.kind))
    yield "deep-nesting", valid

    valid, target = fresh("huge")
    with open(target, "r+b") as f:  # a sparse 200 MB file: refused by its size, never read
        f.truncate(HUGE_BYTES)
    yield "200MB", valid

    valid, target = fresh("dir")
    _replace(target, lambda p: p.mkdir())
    yield "folder", valid

    valid, target = fresh("dangling")
    _replace(target, lambda p: p.symlink_to(p.parent / "nowhere-at-all"))
    yield "dangling-symlink", valid

    valid, target = fresh("fifo")
    _replace(target, lambda p: os.mkfifo(p))
    yield "fifo", valid


def _replace(target: Path, make: Callable[[Path], object]) -> None:
    if target.is_dir() and not target.is_symlink():
        shutil.rmtree(target)
    else:
        target.unlink()
    make(target)


def with_spaces(reader: Reader, tmp: Path) -> Path:
    """The valid input, in a folder and under a name with spaces (it must work as the plain one)."""
    return reader.make(tmp / "a folder with spaces")


def write(path: Path, text: str | bytes) -> Path:
    return _make_at(path, text.encode() if isinstance(text, str) else text)
