"""Privileged baselines: they read ground truth from the environment, so they run inside the sim worker."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from services.agents import Agent, Capabilities
from services.episodes import Episode
from services.nav_types import FORWARD_STEP_M, Action, Observation
from sim_worker.world.env import HouseEnv
from sim_worker.world.follower import ShortestPathFollower


class OracleAgent:
    """The shortest-path follower towards the episode's goal position; stops within `goal_radius`.

    The default radius is one forward step, well inside NRNS's 1 m success radius, so the oracle's
    failures can only come from the follower (a bug) rather than from where it chooses to stop.
    """

    capabilities = Capabilities(observes=False)  # the episode loop need not render for it

    def __init__(self, env: HouseEnv, episode: Episode, goal_radius: float = FORWARD_STEP_M) -> None:
        self.env = env
        self.follower = ShortestPathFollower(
            env.grid, (episode.goal.x, episode.goal.y), goal_radius=goal_radius,
            field_to_goal=env.field_to((episode.goal.x, episode.goal.y)),
        )

    def reset(self, goal: Observation, *, seed: int) -> None:
        """The oracle ignores the goal image: it knows the goal position."""

    def act(self, observation: Observation) -> Action:
        return self.follower.next_action(self.env.pose)


def build_privileged_agent(name: str, options: Mapping[str, Any], env: HouseEnv, episode: Episode) -> Agent:
    if name == "oracle":
        unknown = set(options) - {"goal_radius"}
        if unknown:
            raise ValueError(f"oracle: unknown option(s) {sorted(unknown)}; it takes only 'goal_radius'")
        return OracleAgent(env, episode, **dict(options))
    raise ValueError(f"no privileged agent named {name!r}")
