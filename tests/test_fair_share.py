"""Fair share of the workers between users (issue 26): the order of api.scheduler.fair_share, a property that it never
starves a user with queued work, and the scheduler leasing by it, against the order of before (ApiSettings.fair_share)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pytest
from hypothesis import given, settings, strategies as st

from api.scheduler import JobSpec
from api.scheduler.fair_share import Candidate, lease_order
from tests.test_api_support import api_settings, make_scheduler, make_split, metrics

JOBS = st.lists(
    st.tuples(st.integers(0, 3), st.integers(-1, 1), st.integers(1, 12)),  # (owner index, priority, episodes)
    min_size=1, max_size=8,
)


@dataclass(frozen=True)
class Grant:
    owner: int
    job: int
    holding: dict[int, int]  # leases in flight per user with queued work, just before the grant


def simulate(jobs: list[tuple[int, int, int]], slots: int, finishes: list[int], fair: bool = True) -> list[Grant]:
    """A service with ``slots`` sim slots: fill every free slot with the first job of lease_order that has queued work,
    then finish the in-flight lease ``finishes[i] % len(in flight)`` (then the oldest, until all ran)."""
    queued = [n for _, _, n in jobs]
    served = [0] * len(jobs)
    owner_served: dict[str | None, int] = {}
    flight: list[int] = []  # job index of each lease in flight
    grants: list[Grant] = []
    seq = 0
    for pick in [*finishes, *[0] * sum(queued)]:
        while len(flight) < slots:
            in_flight: dict[str | None, int] = {}
            for j in flight:
                in_flight[str(jobs[j][0])] = in_flight.get(str(jobs[j][0]), 0) + 1
            runnable = [Candidate(i, str(o), p, served[i]) for i, (o, p, _) in enumerate(jobs) if queued[i]]
            if not runnable:
                break
            chosen = lease_order(runnable, in_flight, owner_served, fair_share=fair)[0].job_id
            holding = {jobs[c.job_id][0]: in_flight.get(str(jobs[c.job_id][0]), 0) for c in runnable}
            seq += 1
            served[chosen], queued[chosen] = seq, queued[chosen] - 1
            owner_served[str(jobs[chosen][0])] = seq
            flight.append(chosen)
            grants.append(Grant(jobs[chosen][0], chosen, holding))
        if not flight:
            break
        flight.pop(pick % len(flight))
    return grants


@given(JOBS, st.integers(1, 6), st.lists(st.integers(0, 100), max_size=60))
@settings(max_examples=300, deadline=None)
def test_fair_share_never_starves_a_user_with_queued_work(jobs: list[tuple[int, int, int]], slots: int, finishes: list[int]) -> None:
    """However the leases finish: nobody holding more leases than a user with queued work is served before it, and a
    user with queued work and no lease in flight is served within one grant per other user."""
    grants = simulate(jobs, slots, finishes)
    assert len(grants) == sum(n for _, _, n in jobs)  # every episode is leased once
    owners = {o for o, _, _ in jobs}
    idle_wait = dict.fromkeys(owners, 0)  # grants to others while the user had queued work and no lease
    for g in grants:
        assert g.holding[g.owner] == min(g.holding.values()), g
        for o in owners:
            idle_wait[o] = idle_wait[o] + 1 if o != g.owner and g.holding.get(o) == 0 else 0
            assert idle_wait[o] <= len(owners) - 1, (o, grants)


@given(JOBS, st.integers(1, 6))
@settings(max_examples=200, deadline=None)
def test_shares_stay_equal_while_leases_turn_over(jobs: list[tuple[int, int, int]], slots: int) -> None:
    """With leases finishing oldest first, the users with queued work hold within one lease of each other after each
    grant, once the first round of grants has filled the slots."""
    for g in simulate(jobs, slots, [0] * 200)[slots:]:
        after = {**g.holding, g.owner: g.holding[g.owner] + 1}
        assert max(after.values()) - min(after.values()) <= 1, g


def test_within_a_user_priority_then_round_robin_and_without_fair_share_the_order_of_before() -> None:
    jobs = [Candidate(1, "a", 0, 5), Candidate(2, "a", 2, 9), Candidate(3, "b", 0, 1), Candidate(4, "a", 0, 3)]
    served = {"a": 9, "b": 1}
    assert [c.job_id for c in lease_order(jobs, {"a": 3, "b": 0}, served)] == [3, 2, 4, 1]
    assert [c.job_id for c in lease_order(jobs, {"a": 0, "b": 3}, served)] == [2, 4, 1, 3]
    assert [c.job_id for c in lease_order(jobs, {"a": 1, "b": 1}, served)] == [3, 2, 4, 1]  # a tie: b served longer ago
    assert [c.job_id for c in lease_order(jobs, {"a": 3, "b": 0}, served, fair_share=False)] == [2, 3, 4, 1]


@pytest.mark.parametrize("fair", [True, False])
def test_a_small_job_of_another_user_starts_at_the_next_lease(tmp_path: Path, fair: bool) -> None:
    """Alice's sweep (three jobs, one at priority 1) holds every slot; Bob submits 12 episodes. With fair share Bob's
    job gets the next leases until he holds as many as she does; in the order of before it waits behind her priority job."""
    s = api_settings(tmp_path, fair_share=fair)
    make_split(s.episodes_dir, per_cell=4)  # 24 episodes
    sched = make_scheduler(s)
    alice = [sched.create_job(JobSpec(agent="random", split="test", owner="alice", priority=p)) for p in (1, 0, 0)]
    slots = [sched.request_lease(f"sim-{i}", ["agent-1"]) for i in range(4)]
    assert all(g is not None and g.job_id in alice for g in slots)
    bob = sched.create_job(JobSpec(agent="random", split="test", owner="bob", max_episodes=12))
    went_to = []
    for i in range(4):  # four leases end, one at a time, and each freed slot asks again
        g = slots[i]
        assert g is not None and sched.report_result(g.lease_id, g.job_id, g.episode_key, metrics(), []).stored
        slots[i] = sched.request_lease(f"sim-{i}", ["agent-1"])
        assert slots[i] is not None
        went_to.append("bob" if slots[i].job_id == bob else "alice")  # type: ignore[union-attr]
    # fair: alice's leases end; bob holds 0 < her 3, then 1 < 2; then she holds 1 < his 2, twice: two each
    assert went_to == (["bob", "bob", "alice", "alice"] if fair else ["alice"] * 4)
    assert sched.job_status(bob).owner == "bob"
