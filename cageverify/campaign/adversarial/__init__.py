"""Adversarial testing (the paper's Section 4.3): an A2C agent drives the lead to make the follower crash.

The adversary is trained with :class:`cageverify.train.a2c.A2C` against a *fixed* follower
policy; its training curve is the test: the minimum time headway of every adversary
training episode (the paper's Figures 7-10). Its MDP, its findings and how a saved case
replays: docs/adversarial.md.

The modules: ``adversary`` (the configuration and the MDP), ``run`` (one adversary run,
its findings saved as cases), ``cases`` (a case read back and replayed), ``evaluation``
(the campaign in shards, its summary and figures); this package re-exports their public
names.
"""

from __future__ import annotations

from cageverify.campaign.adversarial.adversary import (
    OBS_SCALE,
    SPEED_RANGES,
    TH_OBS_CAP_S,
    AdversaryConfig,
    AdversaryConfigError,
    action_to_accel,
    adversary_nets,
    adversary_reward,
    lead_command,
    lead_speed_range,
    observation,
    sim_config,
    time_headway,
)
from cageverify.campaign.adversarial.cases import (
    MAX_CASE_FILE_BYTES,
    MAX_EPISODE_STEPS,
    CaseReplay,
    read_case,
    replay_case,
)
from cageverify.campaign.adversarial.evaluation import (
    TASK,
    evaluate,
    plot_adversarial,
    render_markdown,
    run_shard,
    summarise,
)
from cageverify.campaign.adversarial.run import RESULT_VERSION, adversary_run, run_adversary

__all__ = ["MAX_CASE_FILE_BYTES", "MAX_EPISODE_STEPS", "OBS_SCALE", "RESULT_VERSION", "SPEED_RANGES", "TASK",
           "TH_OBS_CAP_S", "AdversaryConfig", "AdversaryConfigError", "CaseReplay", "action_to_accel",
           "adversary_nets", "adversary_reward", "adversary_run", "evaluate", "lead_command", "lead_speed_range",
           "observation", "plot_adversarial", "read_case", "render_markdown", "replay_case", "run_adversary",
           "run_shard", "sim_config", "summarise", "time_headway"]
