"""The vehicle-following simulator of the paper's highway task (PAPER.md).

* :mod:`~cageverify.sim.dynamics`: the host's longitudinal model, one pure step over ``ops``;
* :mod:`~cageverify.sim.lead`: the naturalistic lead and its speed governor;
* :mod:`~cageverify.sim.loop`: cage + dynamics + reward as one closed-loop step;
* :mod:`~cageverify.sim.vector`: N episodes batched through the compiled step;
* :mod:`~cageverify.sim.env`: the gymnasium env and the cage ``ActionWrapper``;
* :mod:`~cageverify.sim.scenario`: scenario files; :mod:`~cageverify.sim.policies`: IDM and random drivers.
"""

ENV_ID = "cageverify/VehicleFollowing-v0"
