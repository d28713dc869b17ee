"""The REST routes, one APIRouter module per resource: jobs (and their results), episodes (and live views),
interventions, agents, leaderboard, splits, workers, health, users (who am I, the audit trail). `deps.py` holds what they share: the scheduler and token dependencies and the
error responses. The app (api/app.py) includes every router of ROUTERS; the dashboard's router is its own
(api/dashboard)."""

from __future__ import annotations

from fastapi import APIRouter

from api.routes import agents, episodes, health, interventions, jobs, leaderboard, splits, users, workers

ROUTERS: tuple[APIRouter, ...] = (jobs.router, episodes.router, interventions.router, agents.router, leaderboard.router,
                                  splits.router, workers.router, health.router, users.router)

__all__ = ["ROUTERS"]
