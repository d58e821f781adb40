"""Every `cageverify` example of the READMEs runs, on a copy of the checkout, with the exit code
the README documents for it.

The convention (README.md, "Tests"):

* an *example* is a line of a fenced ```sh block of a README.md that starts with
  ``cageverify`` (in a block without a language, a transcript, a line starting with
  ``$ cageverify``); ``&&`` chains and ``*`` globs are the only shell syntax allowed;
* its trailing comment may start with ``exit N``: the exit code it gives (default 0);
* a comment line right after it, ``#   quick: cageverify ...``, marks it as slow (more than
  about 20 s): the test runs that reduced form instead (the same command with fewer
  episodes, policies or steps; its own ``exit N`` when the code differs), and
  ``#   quick: none (why)`` runs nothing and only parses the line with the CLI's own parser
  (every subcommand, option and value checked), for campaigns no reduced form brings
  under a minute.

The files git tracks (and the untracked ones it does not ignore: what a commit would hold)
are copied into a scratch folder per lane, as a fresh clone would have them; each lane runs
whole README blocks in order, through tests/system/readme_runner.py (the installed console
script's entry point, importing the heavy libraries once). Two lanes run side by side.
"""

from __future__ import annotations

import glob
import json
import os
import re
import shlex
import subprocess
import sys
import threading
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import pytest

from tests.checkout import REPO, fresh_copy

RUNNER = Path(__file__).resolve().parent / "readme_runner.py"
LANES = max(1, min(2, os.cpu_count() or 1))
HANG_S = 600.0  # a guard against a hung command, never a claim about speed

_EXIT = re.compile(r"^exit (\d+)\b")
_QUICK = re.compile(r"^#\s+quick:\s*(.*)$")
_NONE = re.compile(r"^none\b")
_SHELL = re.compile(r"[|;<>`$]|\(\(")


@dataclass(frozen=True)
class Run:
    """A command line to run (or only parse) and the exit code it must give."""

    text: str
    code: int


@dataclass(frozen=True)
class Example:
    readme: str           # relative to the repository
    line: int             # 1-based
    block: int            # index of its block in the README
    text: str             # the command as written
    code: int             # the exit code the README documents
    run: Run | None       # what the test runs: the example or its quick form; None: parse only
    why_not_run: str = ""

    @property
    def id(self) -> str:
        return f"{self.readme}:{self.line}"


def _split_comment(line: str) -> tuple[str, str]:
    """(command, comment) of a shell line: a '#' outside quotes, at the start or after a blank."""
    quote = ""
    for i, ch in enumerate(line):
        if quote:
            if ch == quote:
                quote = ""
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (i == 0 or line[i - 1].isspace()):
            return line[:i].rstrip(), line[i + 1:].strip()
    return line.rstrip(), ""


def _expected(comment: str, default: int) -> int:
    m = _EXIT.match(comment)
    return int(m[1]) if m else default


def _readmes() -> list[Path]:
    try:
        out = subprocess.run(["git", "-C", str(REPO), "ls-files", "--cached", "--others", "--exclude-standard",
                              "-z", "--", "README.md", "*/README.md"],
                             capture_output=True, check=True).stdout.decode().split("\0")
        return sorted(REPO / p for p in out if p and (REPO / p).is_file())
    except (OSError, subprocess.CalledProcessError):
        return sorted(p for p in REPO.rglob("README.md") if ".venv" not in p.parts and "campaigns" not in p.parts[:-2])


def parse_readme(path: Path, root: Path = REPO) -> tuple[list[Example], list[str]]:
    """The examples of one README, and every line that breaks the convention."""
    rel = path.relative_to(root).as_posix()
    lines = path.read_text(encoding="utf-8").splitlines()
    examples: list[Example] = []
    problems: list[str] = []
    fence: str | None = None
    block = -1
    i = 0
    while i < len(lines):
        raw = lines[i]
        stripped = raw.strip()
        if stripped.startswith("```"):
            if fence is None:
                fence, block = stripped[3:].strip(), block + 1
            else:
                fence = None
            i += 1
            continue
        if fence is None or fence not in ("sh", ""):
            i += 1
            continue
        body = stripped.removeprefix("$ ") if fence == "" else stripped
        if fence == "" and not stripped.startswith("$ "):
            i += 1
            continue
        if not body.startswith("cageverify "):
            if _QUICK.match(stripped):
                problems.append(f"{rel}:{i + 1}: a quick form not right after an example")
            i += 1
            continue
        command, comment = _split_comment(body)
        code = _expected(comment, 0)
        if _SHELL.search(command.replace("&&", "")):
            problems.append(f"{rel}:{i + 1}: shell syntax other than && and globs: {command}")
        run: Run | None = Run(command, code)
        why = ""
        nxt = lines[i + 1].strip() if i + 1 < len(lines) else ""
        q = _QUICK.match(nxt)
        if q:
            quick, qcomment = _split_comment(q[1])
            if _NONE.match(quick):
                run, why = None, (quick.removeprefix("none").strip(" ()") or "no reduced form")
            elif not quick.startswith("cageverify "):
                problems.append(f"{rel}:{i + 2}: a quick form is a cageverify command or 'none (why)'")
            else:
                run = Run(quick, _expected(qcomment, code))
                if _subcommand(quick) != _subcommand(command):
                    problems.append(f"{rel}:{i + 2}: the quick form runs another command than the example")
            i += 1
        examples.append(Example(rel, i + 1 - (1 if q else 0), block, command, code, run, why))
        i += 1
    return examples, problems


def _subcommand(command: str) -> list[str]:
    """The command words before the first option or argument that names a file."""
    words = []
    for w in shlex.split(command)[1:]:
        if w.startswith("-") or "/" in w or "." in w or w == "&&":
            break
        words.append(w)
    return words[:2]


ALL: list[Example] = []
PROBLEMS: list[str] = []
for _readme in _readmes():
    _ex, _pb = parse_readme(_readme)
    ALL += _ex
    PROBLEMS += _pb
RUN = [e for e in ALL if e.run is not None]
PARSE_ONLY = [e for e in ALL if e.run is None]


# ------------------------------------------------------------------ the scratch checkouts and the runner


class Lane:
    """A scratch checkout and a runner process serving it."""

    def __init__(self, root: Path) -> None:
        self.root = root
        env = {**os.environ, "PYTHONPATH": str(root), "COLUMNS": "160", "MPLBACKEND": "Agg",
               "PYTHONDONTWRITEBYTECODE": "1"}
        env.pop("CI", None)
        self.proc = subprocess.Popen([sys.executable, str(RUNNER)], cwd=root, env=env, stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True)
        ready = json.loads(self._out().readline() or "{}")
        assert ready.get("ready"), "the README runner did not start"
        self.lock = threading.Lock()
        self.n = 0

    def _out(self) -> IO[str]:
        assert self.proc.stdout is not None
        return self.proc.stdout

    def run(self, argv: list[str], log: Path) -> dict[str, Any]:
        assert self.proc.stdin is not None
        self.proc.stdin.write(json.dumps({"argv": argv, "cwd": str(self.root), "log": str(log),
                                          "timeout_s": HANG_S}) + "\n")
        self.proc.stdin.flush()
        line = self._out().readline()
        assert line, "the README runner died"
        reply: dict[str, Any] = json.loads(line)
        return reply

    def close(self) -> None:
        if self.proc.stdin is not None:
            self.proc.stdin.close()
        self.proc.wait(timeout=30)


def argvs(command: str, cwd: Path) -> list[list[str]]:
    """A command line as argument vectors: split at ``&&``, globs expanded in ``cwd``
    (a glob matching nothing stays as written, as in sh)."""
    out: list[list[str]] = [[]]
    for word in shlex.split(command):
        if word == "&&":
            out.append([])
        elif any(c in word for c in "*?["):
            out[-1] += sorted(glob.glob(word, root_dir=cwd)) or [word]
        else:
            out[-1].append(word)
    return out


@dataclass(frozen=True)
class Outcome:
    code: int | None
    seconds: float
    log: str
    timed_out: bool = False


def _run_block(lane: Lane, examples: list[Example], logs: Path) -> dict[str, Outcome]:
    out: dict[str, Outcome] = {}
    for ex in examples:
        assert ex.run is not None
        code: int | None = 0
        seconds, text, timed_out = 0.0, "", False
        for argv in argvs(ex.run.text, lane.root):
            lane.n += 1
            log = logs / f"{lane.root.name}-{lane.n:03d}.log"
            reply = lane.run(argv, log)
            seconds += float(reply["seconds"])
            text += f"$ {shlex.join(argv)}\n" + (log.read_text(errors="replace") if log.exists() else "")
            text += reply.get("error", "")
            code, timed_out = reply["code"], bool(reply["timed_out"])
            if code != 0:
                break
        out[ex.id] = Outcome(code, seconds, text, timed_out)
    return out


@pytest.fixture(scope="module")
def outcomes(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Outcome]]:
    """Every runnable example run once: README blocks spread over the lanes, each block in order."""
    blocks: dict[tuple[str, int], list[Example]] = {}
    for ex in RUN:
        blocks.setdefault((ex.readme, ex.block), []).append(ex)
    logs = tmp_path_factory.mktemp("readme-logs")
    lanes = [Lane(fresh_copy(tmp_path_factory.mktemp(f"checkout{k}"))) for k in range(LANES)]
    free: list[Lane] = list(lanes)
    cond = threading.Condition()

    def work(examples: list[Example]) -> dict[str, Outcome]:
        with cond:
            cond.wait_for(lambda: bool(free))
            lane = free.pop()
        try:
            return _run_block(lane, examples, logs)
        finally:
            with cond:
                free.append(lane)
                cond.notify()

    results: dict[str, Outcome] = {}
    try:
        with ThreadPoolExecutor(max_workers=LANES) as pool:
            for part in pool.map(work, blocks.values()):
                results.update(part)
        yield results
    finally:
        for lane in lanes:
            lane.close()


# ------------------------------------------------------------------ the tests


def test_the_readmes_follow_the_example_convention() -> None:
    assert not PROBLEMS, "\n".join(PROBLEMS)
    readmes = {e.readme for e in ALL}
    assert {"README.md", "reports/README.md", "training/README.md"} <= readmes
    assert sum(e.readme == "README.md" for e in ALL) >= 20
    assert len(PARSE_ONLY) <= 3, [e.id for e in PARSE_ONLY]  # the exceptions stay exceptions


def test_the_convention_parser_reads_exit_codes_and_quick_forms(tmp_path: Path) -> None:
    text = ("x\n```sh\n# a comment\ncageverify prove   # exit 1: a refutation\n"
            "cageverify evaluate ncap a/b c/d -o out   # long\n#   quick: cageverify evaluate ncap c/d -o out   # exit 0\n"
            "cageverify evaluate naturalistic --shipped -o n   # exit 1\n#   quick: none (hours)\n"
            "make evidence\n```\n```\n$ cageverify rss   # exit 1\nnot a command\n```\n```python\ncageverify x\n```\n")
    (tmp_path / "README.md").write_text(text, encoding="utf-8")
    examples, problems = parse_readme(tmp_path / "README.md", tmp_path)
    assert not problems
    got = [(e.line, e.text, e.code, e.run, e.why_not_run) for e in examples]
    assert got == [
        (4, "cageverify prove", 1, Run("cageverify prove", 1), ""),
        (5, "cageverify evaluate ncap a/b c/d -o out", 0, Run("cageverify evaluate ncap c/d -o out", 0), ""),
        (7, "cageverify evaluate naturalistic --shipped -o n", 1, None, "hours"),
        (12, "cageverify rss", 1, Run("cageverify rss", 1), ""),
    ]
    assert argvs("cageverify repair -o r.toml && cageverify prove r.toml", tmp_path) == [
        ["cageverify", "repair", "-o", "r.toml"], ["cageverify", "prove", "r.toml"]]
    (tmp_path / "t").mkdir()
    for n in ("b.parquet", "a.parquet"):
        (tmp_path / "t" / n).write_bytes(b"")
    assert argvs("cageverify audit t/*.parquet x/*.parquet", tmp_path) == [
        ["cageverify", "audit", "t/a.parquet", "t/b.parquet", "x/*.parquet"]]


@pytest.mark.parametrize("example", RUN, ids=[e.id for e in RUN])
def test_a_readme_example_gives_its_documented_exit_code(example: Example, outcomes: dict[str, Outcome]) -> None:
    assert example.run is not None
    got = outcomes[example.id]
    tail = got.log[-4000:]
    assert not got.timed_out, f"{example.run.text}: still running after {HANG_S:.0f} s\n{tail}"
    assert got.code == example.run.code, (
        f"{example.id}: `{example.run.text}` exited {got.code}, the README documents {example.run.code}\n{tail}")


def _parse(argv: list[str]) -> None:
    """Parse an argument vector with the CLI's own parser (no command runs)."""
    import typer.main

    from cageverify import cli

    cmd: Any = typer.main.get_command(cli.app)
    name, args, parent = "cageverify", argv[1:], None
    while True:
        ctx = cmd.make_context(name, list(args), parent=parent)
        rest = [*getattr(ctx, "_protected_args", []), *ctx.args]
        if not hasattr(cmd, "resolve_command") or not rest:
            return
        name, cmd, args = cmd.resolve_command(ctx, rest)
        parent = ctx


@pytest.mark.parametrize("example", PARSE_ONLY, ids=[e.id for e in PARSE_ONLY])
def test_an_example_too_long_to_run_parses(example: Example) -> None:
    assert example.why_not_run
    for argv in argvs(example.text, REPO):
        _parse(argv)


def test_parsing_catches_a_misspelt_option_or_command() -> None:
    with pytest.raises(Exception, match="No such option: --shiped"):
        _parse(["cageverify", "evaluate", "naturalistic", "--shiped"])
    with pytest.raises(Exception, match="No such command"):
        _parse(["cageverify", "evaluat", "naturalistic"])
