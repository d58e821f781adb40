"""Closed-loop analysis of the cage-protected vehicle: what the cage guarantees on its own.

* :mod:`cageverify.analysis.bmc`: bounded model checking of the closed loop in z3
  (policy and lead both adversaries), counterexamples replayed in the simulator;
  invariants by one-step induction (docs/closed_loop.md);
* :mod:`cageverify.analysis.query`: the question a BMC query asks (box, lead, budgets);
* :mod:`cageverify.analysis.step_graph`: the closed-loop step traced into an exact graph;
* :mod:`cageverify.analysis.interval`: intervals and outward-rounded scalar operations;
* :mod:`cageverify.analysis.enclosure`: affine-arithmetic enclosures of one traced step;
* :mod:`cageverify.analysis.paving`: reachability by box paving (long horizons);
* :mod:`cageverify.analysis.certify`: exact rational certificates of a counterexample;
* :mod:`cageverify.analysis.z3work`: the budgeted z3 solver;
* :mod:`cageverify.analysis.envelope`: the proved/refuted/unknown region over a grid;
* :mod:`cageverify.analysis.rss`: Mobileye's RSS safe distance and the cage's relation to it;
* :mod:`cageverify.analysis.repair`: the least intrusive cage with the wanted properties (cvxpy);
* :mod:`cageverify.analysis.lipschitz`: certified Lipschitz bounds of a trained actor (LipSDP).
"""
