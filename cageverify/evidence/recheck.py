"""Which commands ``cageverify report recheck`` may run from a record (which may come from
someone else): only cageverify's own evidence commands, with paths inside the checkout.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from cageverify.evidence.parsing import json_type
from cageverify.evidence.schema import EvidenceError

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
            raise EvidenceError(src, f"recheck[{i}]", f"must be a string, not {json_type(a)}: refused to run")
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
