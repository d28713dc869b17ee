"""The order in which runnable jobs are offered the next lease.

Fair share (the default): the user with the fewest leases in flight first, so that each user with queued work holds
an equal share of the leases in flight as they turn over; between users holding as many, the one served longest ago;
within a user's jobs, higher priority first, then the job served longest ago (round robin between equals).
Without it (ApiSettings.fair_share false): priority, then the job served longest ago, whoever owns it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass


@dataclass(frozen=True)
class Candidate:
    job_id: int
    owner: str | None
    priority: int
    last_served_seq: int


def lease_order(jobs: Sequence[Candidate], in_flight: Mapping[str | None, int], owner_served: Mapping[str | None, int],
                fair_share: bool = True) -> list[Candidate]:
    """``jobs`` in the order to try them; ``in_flight``: leased episodes per owner; ``owner_served``: the serve sequence
    number of each owner's latest lease, over all its jobs (finished ones too, or a user whose job just ran out would
    seem never served)."""
    if not fair_share:
        return sorted(jobs, key=lambda j: (-j.priority, j.last_served_seq, j.job_id))
    return sorted(jobs, key=lambda j: (in_flight.get(j.owner, 0), owner_served.get(j.owner, 0), -j.priority,
                                       j.last_served_seq, j.job_id))
