"""The shard runner as the campaigns import it: :mod:`cageverify.shards`, the one
implementation, which moved below the analysis layer so that the envelope runs on it
too. This alias keeps the campaign modules byte for byte as their evidence records
fingerprinted them (a changed import line would make EV-naturalistic, EV-adversarial
and EV-ncap stale without changing a number); the next regeneration of the campaigns
imports :mod:`cageverify.shards` directly and removes it."""

from cageverify.shards import (
    BACKENDS,
    CAMPAIGN_NOT_CODE,
    SUMMARY_PENDING,
    CampaignError,
    Gathered,
    Shard,
    code_digest,
    execute,
    finished,
    key_part,
    locked,
    run,
    summary_set,
)

__all__ = ["BACKENDS", "CAMPAIGN_NOT_CODE", "SUMMARY_PENDING", "CampaignError", "Gathered", "Shard", "code_digest",
           "execute", "finished", "key_part", "locked", "run", "summary_set"]
