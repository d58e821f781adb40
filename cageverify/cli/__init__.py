"""The `cageverify` command line: parse, call the library, render.

One module per family of commands (:mod:`.prove`, :mod:`.sim`, :mod:`.train`,
:mod:`.evaluate`, :mod:`.analysis`, :mod:`.report`), what they share in :mod:`.common`.
A command imports what it uses when it runs: importing the CLI loads typer, the standard
library and :mod:`cageverify.errors` / :mod:`cageverify.io`, nothing heavier, so that
``cageverify --help`` does not wait for numpy, z3, torch or ReportLab. The modules that
define commands do without ``from __future__ import annotations``: typer reads every
command's signature at each start, and annotations kept as strings would be compiled
anew each time (a tenth of a second); a type named only for mypy is quoted instead.

Exit codes: 0 all good, 1 a violation or refutation found, 2 bad input or usage, 3
inconclusive (an unknown verdict, or an internal error of cageverify):
:func:`cageverify.cli.common.exit_code`.
"""

import logging
import sys
from typing import Annotated

import typer

from cageverify.cli import analysis, evaluate, prove, report, sim, train
from cageverify.cli.common import (
    EXIT_BAD_INPUT,
    EXIT_INCONCLUSIVE,
    print_stderr_line,
    stdout_console,
)
from cageverify.io import printable

__all__ = ["app", "main"]

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False, rich_markup_mode=None,
                  help="Formal verification and analysis of rule-based virtual safety cages.")


@app.callback()
def _configure_logging(verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Log progress to stderr.")]
                       = False) -> None:
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)


# the order of `cageverify --help`
app.command("prove")(prove.prove)
app.command("plot")(prove.plot)
app.command("simulate")(sim.simulate)
app.command("audit")(sim.audit)
app.command("train")(train.train)
app.command("plot-training")(train.plot_training)
app.command("plot-reward")(train.plot_reward)
app.command("results")(train.results)
app.command("check-ledger")(prove.check_ledger)
app.command("replay")(sim.replay)
app.command("train-a2c")(train.train_a2c)
app.command("envelope")(analysis.envelope)
app.command("invariant")(analysis.invariant)
app.command("rss")(analysis.rss)
app.command("repair")(analysis.repair)
app.command("lipschitz")(analysis.lipschitz)
app.command("recheck", help="Re-run every evidence record's command (= report recheck).")(report.recheck)
app.command("record", context_settings={"allow_extra_args": True, "ignore_unknown_options": True})(report.record)
app.add_typer(evaluate.evaluate_app, name="evaluate")
app.add_typer(report.report_app, name="report")


def main(argv: list[str] | None = None) -> None:
    """The console script: every way out is an exit code and at most one line on stderr.

    A usage error (unknown option, a value of the wrong type) is one line and exit 2; an
    exception no command turned into a finding is a bug in cageverify, shown as one line
    and exit 3 (``CAGEVERIFY_DEBUG=1`` shows its traceback)."""
    import os

    try:
        code = app(args=argv, standalone_mode=False)
    except typer.TyperException as e:  # typer's own click: usage errors, bad parameters
        message = e.format_message()
        ctx = getattr(e, "ctx", None)
        if not message and ctx is not None:  # no arguments at all: the help, as click shows it
            stdout_console().print(ctx.get_help(), highlight=False, markup=False, emoji=False)
            sys.exit(EXIT_BAD_INPUT)
        where = f"{ctx.command_path}: " if ctx is not None else ""
        print_stderr_line(f"error: {where}{message}")
        sys.exit(e.exit_code if e.exit_code in (1, 2, 3) else EXIT_BAD_INPUT)
    except (typer.Abort, KeyboardInterrupt):
        print_stderr_line("interrupted")
        sys.exit(130)
    except Exception as e:  # the last line of defence: never a traceback
        if os.environ.get("CAGEVERIFY_DEBUG"):
            raise
        print_stderr_line(f"internal error: {printable(type(e).__name__ + ': ' + str(e))[:500]} (a bug in "
                          "cageverify: rerun with CAGEVERIFY_DEBUG=1 for the traceback)")
        sys.exit(EXIT_INCONCLUSIVE)
    sys.exit(code if isinstance(code, int) else 0)

