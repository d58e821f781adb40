"""The plain-text report of a repair, for the CLI."""

from __future__ import annotations

from fractions import Fraction

from cageverify.analysis.repair.repairing import RepairResult
from cageverify.prover.engine import ProofVerdict, format_value


def _show(x: Fraction) -> str:
    exact = format_value(x)
    return exact if len(exact) <= 10 else f"{float(x):.6g}"


def render(result: RepairResult) -> str:
    """Plain-text report of a repair for the CLI."""
    lines = [f"repair: {result.source_name} -> {result.spec.name}"
             + (f" ({result.path})" if result.path is not None else ""),
             f"knot step {_show(result.knot_step)} s; objective: integrated extra braking"
             + (f" + {result.smoothness:g} x smoothness" if result.smoothness > 0 else "")]
    if result.rss is not None:
        r = result.rss
        d = r.domain
        lines.append(f"RSS: frictions {', '.join(format_value(m) for m in r.frictions)}; v_host in "
                     f"[{_show(d.v_host_min_mps)}, {_show(d.v_host_max_mps)}], v_lead in "
                     f"[{_show(d.v_lead_min_mps)}, {_show(d.v_lead_max_mps)}] m/s; brake >= "
                     f"{_show(r.min_brake)} below the RSS headway")
    for c in result.cages:
        lines.append("")
        lines.append(f"{c.name} ({c.metric.value}, knots over [0, {_show(c.range_end)}]): "
                     + ("changed" if c.changed else "unchanged") + f", LP {c.solver_status} in "
                     f"{c.solve_seconds:.3f} s")
        if c.rss_headway_s is not None and c.rss_knot_s is not None:
            lines.append(f"  RSS headway TH* = {float(c.rss_headway_s):.4f} s ({format_value(c.rss_headway_s)}), "
                         f"brakes until the knot {_show(c.rss_knot_s)} s")
        if c.changed:
            regions = ", ".join(f"({_show(a)}, {_show(b)})" for a, b in c.regions)
            lines.append(f"  max extra brake {_show(c.max_extra)} {c.max_extra_side} {_show(c.max_extra_at)} s")
            lines.append(f"  integrated extra brake {_show(c.extra_integral)} brake*s "
                         f"(original {_show(c.original_integral)} over the range; LP said "
                         f"{c.solver_objective:.6g}); extra braking on {regions}")
        lines.append("  segments: " + "; ".join(
            f"<= {_show(s.upto)}: {_show(s.slope)} m + {_show(s.intercept)}" for s in c.segments)
            + f"; above: {_show(c.above)}")
    if result.proof is not None:
        cnt = result.proof.counts()
        lines.append("")
        lines.append(f"prove(repaired): {cnt['proved']} proved, {cnt['refuted']} refuted, "
                     f"{cnt['unknown']} unknown, {cnt['error']} errors"
                     + (" -- proved in full" if result.proved_in_full else ""))
        for res in result.proof.results:
            if res.verdict is not ProofVerdict.PROVED:
                lines.append(f"  {res.id}: {res.verdict.value} {res.reason or ''}".rstrip())
    for chk in result.rss_checks:
        lines.append(f"cage vs RSS at mu = {format_value(chk.friction)}: {chk.verdict.value}"
                     + (f" ({chk.result.reason})" if chk.result.reason else ""))
    return "\n".join(lines) + "\n"


__all__ = ["render"]
