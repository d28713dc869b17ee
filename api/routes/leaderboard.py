"""The leaderboard: agents ranked by success on a split and subset, one table per episode set (api/leaderboard.py)."""

from __future__ import annotations

import dataclasses
from typing import Annotated

from fastapi import APIRouter, Query

from api.episode_selection import NAME_PATTERN
from api.leaderboard import leaderboard
from api.routes.deps import SchedulerDep
from api.schemas import LeaderboardOut

router = APIRouter(tags=["leaderboard"])


@router.get("/leaderboard", response_model=LeaderboardOut, summary="Agents ranked by success on a split and subset",
            description="One row per agent, variant and checkpoint, from its latest job that finished with every episode done, "
            "with success and SPL and their 95 % intervals over the episodes and Table 1's averages; jobs that ran different "
            "episode sets (filters, max_episodes, failures_of) are in different tables.")
def get_leaderboard(
    scheduler: SchedulerDep,
    split: Annotated[str, Query(pattern=NAME_PATTERN.pattern, max_length=128, description="episode split")],
    subset: Annotated[str | None, Query(pattern=NAME_PATTERN.pattern, max_length=128,
                                        description="named subset; absent: jobs of the whole split")] = None,
) -> LeaderboardOut:
    tables = [{"episode_set": t.episode_set, "episodes": t.episodes,
               "rows": [{**dataclasses.asdict(r), "job": f"/jobs/{r.job_id}"} for r in t.rows]}
              for t in leaderboard(scheduler, split, subset)]
    return LeaderboardOut.model_validate({"split": split, "subset": subset, "tables": tables})
