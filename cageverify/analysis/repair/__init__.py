"""The least intrusive repair of a cage spec, as a linear programme (cvxpy).

Each cage is replaced by the one that brakes *least* among those that are continuous,
monotone, within [0, 1], brake fully at contact and never brake less than the given
cage (optionally: brake wherever the gap may be closer than RSS allows); the repaired
spec is written exactly, read back, checked and proved. The LP, its exact read-back
and the RSS requirement: docs/repair.md.

The modules: ``lp`` (one cage's LP, made exact), ``writing`` (the repaired spec as
TOML), ``repairing`` (:func:`repair` of a whole spec), ``summary`` (the CLI's text);
this package re-exports their public names.
"""

from __future__ import annotations

from cageverify.analysis.repair.lp import CageRepair, RepairError, SolverError
from cageverify.analysis.repair.repairing import (
    DEFAULT_KNOT_STEP,
    DEFAULT_RANGES,
    RepairResult,
    RssRequirement,
    repair,
)
from cageverify.analysis.repair.summary import render
from cageverify.analysis.repair.writing import render_toml, toml_number

__all__ = [
    "DEFAULT_KNOT_STEP", "DEFAULT_RANGES", "CageRepair", "RepairError", "RepairResult",
    "RssRequirement", "SolverError", "render", "render_toml", "repair", "toml_number",
]
