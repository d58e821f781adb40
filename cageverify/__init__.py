"""cageverify: formal verification and analysis of rule-based virtual safety cages.

The cage rules of a spec (:mod:`cageverify.spec`) are written once over a small
operations interface (:mod:`cageverify.ops`, :mod:`cageverify.rules`) and
evaluated by the runtime (numpy, torch), the prover (z3) and exact rationals.
"""

import logging

__version__ = "0.1.0"

logging.getLogger(__name__).addHandler(logging.NullHandler())
