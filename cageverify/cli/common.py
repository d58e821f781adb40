"""What every command of the CLI shares: the consoles, the one-line errors, the exit codes,
the options several commands take, and the checks of output folders.

Light on purpose: typer, the standard library and :mod:`cageverify.errors` /
:mod:`cageverify.io` at import; rich's console loads on its first use, so that
``cageverify --help`` and a command that fails on its input never pay for it.
"""

from __future__ import annotations

import enum
import functools
import math
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, NoReturn, Protocol

import typer

from cageverify.errors import InputError
from cageverify.io import folder_lock, printable

if TYPE_CHECKING:
    from rich.console import Console

    from cageverify.spec import CageSpec

# ---------------------------------------------------------------- exit codes

#: the exit codes of every command: all good, a finding (a violation, a refutation, a
#: collision), bad input or usage, inconclusive (an unknown verdict, or cageverify's own failure)
EXIT_OK, EXIT_FINDING, EXIT_BAD_INPUT, EXIT_INCONCLUSIVE = 0, 1, 2, 3

#: what an outcome says, by the verdicts of the prover (prover.engine.ProofVerdict) and of the
#: evidence records (evidence.Verdict); True is a check that held, False a finding
_OUTCOME_KIND = {"proved": "held", "pass": "held", "refuted": "finding", "fail": "finding",
                 "unknown": "undecided", "inconclusive": "undecided", "error": "error"}


def exit_code(outcomes: Iterable[bool | str | enum.Enum], *, undecided_outweighs_finding: bool = False) -> int:
    """The exit code of a command from the outcomes of what it checked.

    Each outcome is True (held) or False (a finding), or a verdict of the prover (proved,
    refuted, unknown, error) or of an evidence record (pass, fail, inconclusive), as a
    string or as its enum. 3 when cageverify failed on any of them (error); else 1 when
    any is a finding; else 3 when any is undecided; else 0 (also for no outcome at all).
    ``undecided_outweighs_finding``: 3 for an undecided outcome even beside a finding
    (the RSS sweep, whose record is inconclusive then: :attr:`RssSweep.exit_code`)."""
    kinds = set()
    for o in outcomes:
        if not isinstance(o, str | enum.Enum):  # a truth value (numpy's too)
            kinds.add("held" if o else "finding")
            continue
        value = o.value if isinstance(o, enum.Enum) else o
        if value not in _OUTCOME_KIND:
            raise ValueError(f"not an outcome: {o!r}")
        kinds.add(_OUTCOME_KIND[value])
    if "error" in kinds or (undecided_outweighs_finding and "undecided" in kinds):
        return EXIT_INCONCLUSIVE
    if "finding" in kinds:
        return EXIT_FINDING
    return EXIT_INCONCLUSIVE if "undecided" in kinds else EXIT_OK


# ---------------------------------------------------------------- output


@functools.cache
def stdout_console() -> Console:
    """The console tables and results are printed on (rich, loaded on first use)."""
    from rich.console import Console

    return Console()


@functools.cache
def stderr_console() -> Console:
    """The console of progress bars and notes on stderr."""
    from rich.console import Console

    return Console(stderr=True)


def note(text: str, *, stderr: bool = False) -> None:
    """A line of plain text (no markup, no highlighting) on stdout or stderr."""
    (stderr_console() if stderr else stdout_console()).print(text, highlight=False, markup=False)


def print_stderr_line(text: str) -> None:
    """``text`` as exactly one line on stderr, whatever it holds (control characters escaped)."""
    typer.echo(printable(text), err=True)


def exit_bad_input(e: InputError) -> NoReturn:
    """Bad input: one line naming the file, the field and the problem, exit 2."""
    print_stderr_line(f"error: {e.line()}")
    raise typer.Exit(EXIT_BAD_INPUT)


def exit_unanswered(e: Exception) -> NoReturn:
    """A solver that gave no usable answer, or cageverify contradicting itself: one line, exit 3."""
    print_stderr_line(f"error: {e}")
    raise typer.Exit(EXIT_INCONCLUSIVE)


def exit_internal_error(e: BaseException) -> NoReturn:
    """cageverify's own failure caught by a command (exit 3): one line naming it, never a traceback."""
    text = " ".join(str(e).split())
    if len(text) > 400:
        text = f"{text[:400]}... ({len(text) - 400} more characters)"
    print_stderr_line(f"error: internal error of cageverify: {text or type(e).__name__}")
    raise typer.Exit(EXIT_INCONCLUSIVE)


class ProgressUpdate(Protocol):
    """What a progress bar's block calls: how far, of how much (and a new description)."""

    def __call__(self, done: int, total: int, description: str | None = None) -> None: ...


@contextmanager
def progress_bar(description: str, *, total: int | None = None, quiet: bool = False) -> Iterator[ProgressUpdate]:
    """A transient progress bar on stderr for the block; yields ``update(done, total)``
    (and a new description)."""
    from rich.progress import Progress

    with Progress(console=stderr_console(), transient=True, disable=quiet) as prog:
        task = prog.add_task(description, total=total)

        def update(done: int, total: int | None, description: str | None = None) -> None:
            prog.update(task, completed=done, total=total, description=description)

        yield update


# ---------------------------------------------------------------- checks of options


def ensure_output_dir(path: Path | None, option: str) -> None:
    """Fail with exit 2 unless ``path`` is (or can be made) a folder."""
    if path is None:
        return
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        exit_bad_input(InputError(path, option, f"cannot use as an output folder: {e.strerror or e}"))


def lock_output_dir(ctx: typer.Context, folder: Path, option: str) -> None:
    """Lock an output folder until the command ends (its context exits the lock, also on an
    exit code or an error): a second cageverify run into it is one line and exit 2, never a race."""
    try:
        ctx.with_resource(folder_lock(folder, option))
    except InputError as e:
        exit_bad_input(e)


def refuse_non_finite(value: float | None) -> float | None:
    """A float option's callback: NaN is refused (a range check alone lets it through)."""
    if value is not None and not math.isfinite(value):
        raise typer.BadParameter(f"{value} is not a finite number")
    return value


def resolve_spec(spec: str | None) -> CageSpec:
    """The cages of a spec argument (a file or a bundled name); bad input is one line, exit 2."""
    from cageverify import spec as specmod

    try:
        return specmod.resolve(spec)
    except InputError as e:
        exit_bad_input(e)


def write_evidence(write: Callable[..., Any], *args: Any, **kw: Any) -> Any:
    """Write an evidence record (a function of cageverify.records); a path it cannot
    fingerprint is bad input."""
    try:
        return write(*args, **kw)
    except InputError as e:
        exit_bad_input(e)


# ---------------------------------------------------------------- options several commands take

SpecArg = Annotated[str | None, typer.Argument(
    help="Cage spec: a TOML file or a bundled name. Default: the paper's cages (kuutti2021).",
    show_default=False)]
SpecOpt = Annotated[str | None, typer.Option(help="Cage spec (file or bundled name); default kuutti2021.")]

EvidenceOpt = Annotated[Path | None, typer.Option("--evidence", metavar="DIR", help="Also write this run's "
                                                  "evidence record (JSON) into DIR, for `cageverify report`.")]

#: z3's work budget decides verdicts (cageverify.prover.engine); --timeout is only the outer guard
RlimitOpt = Annotated[int, typer.Option("--rlimit", metavar="N", min=1, help="z3's work budget per query, in "
                                        "resource units: an unknown it gives is the same on any machine.")]
GuardOpt = Annotated[float, typer.Option("--timeout", metavar="S", min=0.1, max=1e6, callback=refuse_non_finite,
                                         help="Outer wall-clock guard per query, in seconds; an answer it cuts short is unknown and marked "
                                         "not reproducible.")]
#: = prover.engine.DEFAULT_RLIMIT, DEFAULT_GUARD_S (spelled out: z3 loads only when a command runs)
DEFAULT_RLIMIT, DEFAULT_GUARD_S = 32_000_000, 600.0

JobsOpt = Annotated[int, typer.Option("--jobs", "-j", help="Parallel shards (local processes, or Ray CPUs "
                                      "of a new local instance).", min=1)]


BackendOpt = Annotated[str, typer.Option(help="Where shards run: local (processes) or ray.")]
AddressOpt = Annotated[str | None, typer.Option(help="Ray cluster address (default: start a local instance).")]
