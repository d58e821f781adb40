"""The cage's safety envelope: one BMC query (:func:`cageverify.analysis.bmc.bmc`) per grid cell.

The grid spans host speed, time headway, closing speed (v_host - v_lead),
friction and the lead's maximum deceleration. What a cell is, explicitly:

* ``cells="box"`` (default): the grid point is the *centre* of a box of
  initial states, host speed +- ``half_widths[0]``, TH +- ``half_widths[1]``,
  closing speed +- ``half_widths[2]`` (by default half the spacing, so the boxes
  tile the grid); host acceleration 0. Friction and the lead's deceleration are
  the cell's exact values, not intervals. ``proved`` means *every* initial state
  of the box is proved; ``refuted`` means *some* state of the box (the
  counterexample's, given) collides;
* ``cells="point"``: the grid point alone.

Each cell is classified ``proved`` / ``refuted`` / ``unknown`` / ``error`` with
the meaning of :class:`~cageverify.analysis.bmc.BmcResult` (a bounded claim over
the horizon; ``unknown`` records how many steps *were* proved collision-free).

With a learned policy in the loop (``policy=``, a shipped policy folder) each cell
asks :func:`~cageverify.analysis.bmc.policy.bmc_policy` instead: can the lead drive
*this* policy, with the cage on or off, into a collision from the cell?

Results are cached on disk under a digest of everything they depend on (the cages'
content, vehicle parameters, grid, BMC configuration, the policy's weights, encoding,
package version and the code that decides the cells), so a rerun is instant. The
cells run as shards (:mod:`cageverify.shards`: local processes or Ray), so an
interrupted run resumes from its finished shards (:mod:`.run`).

* :mod:`.grid`: the grid, a cell, a result, the digest;
* :mod:`.run`: the sharded run;
* :mod:`.standstill`: host and lead at rest;
* :mod:`.render`: the table and the heat maps.
"""

from cageverify.analysis.envelope.grid import (
    ENVELOPE_CONFIG,
    VERDICTS,
    EnvelopeCell,
    EnvelopeGrid,
    EnvelopeResult,
    default_cache_dir,
    envelope_digest,
)
from cageverify.analysis.envelope.render import plot_envelope, render_summary
from cageverify.analysis.envelope.run import SHARD_CELLS, policy_identity, run_envelope
from cageverify.analysis.envelope.standstill import (
    STANDSTILL_GAP_M,
    STANDSTILL_STEPS,
    render_standstill,
    standstill,
)

__all__ = ["ENVELOPE_CONFIG", "SHARD_CELLS", "STANDSTILL_GAP_M", "STANDSTILL_STEPS", "VERDICTS", "EnvelopeCell",
           "EnvelopeGrid", "EnvelopeResult", "default_cache_dir", "envelope_digest", "plot_envelope",
           "policy_identity", "render_standstill", "render_summary", "run_envelope", "standstill"]
