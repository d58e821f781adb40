"""Exceptions the toolkit raises on purpose.

The CLI turns an :class:`InputError` into one line on stderr and exit code 2;
anything else escaping is a bug in cageverify, never the user's fault.
"""

from __future__ import annotations

from pathlib import Path


class CageverifyError(Exception):
    """Base class of every error raised deliberately by cageverify."""


class InputError(CageverifyError):
    """Bad input: a file, a field in it, and what is wrong with it.

    ``str(err)`` is the single line the CLI prints, e.g.
    ``specs/x.toml: cage[0].segments[2].upto: bounds must be strictly ascending``.
    """

    def __init__(self, source: str | Path | None, field: str | None, problem: str) -> None:
        self.source = str(source) if source is not None else None
        self.field = field
        self.problem = problem
        super().__init__(self.line())

    def line(self) -> str:
        parts = [p for p in (self.source, self.field) if p]
        parts.append(self.problem)
        return ": ".join(parts)


class SpecError(InputError):
    """A cage specification that cannot be read or is malformed."""


class InternalError(CageverifyError):
    """cageverify contradicted itself (e.g. a counterexample that does not replay).

    Never a verdict about the user's system: it means a bug in cageverify.
    """
