"""A minimal, well-formed index.json body for test builds made of hand-written shards."""

from __future__ import annotations


def index_of(shards) -> dict:
    """`totals` and `shards` for a list of `ShardInfo`: every sample accepted, none rejected."""
    n = sum(s.samples for s in shards if s.format == shards[0].format) if shards else 0
    totals = {"actions_read": n, "accepted": n, "rejected": 0, "rejected_by_reason": {}}
    return {"totals": totals, "shards": [s.to_json() for s in shards]}
