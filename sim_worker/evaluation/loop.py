"""One episode, start to end: the loop shared by in-process evaluation and the sim worker.

Both paths call `run_episode` with an Agent (in-process, or a proxy that talks to an agent worker over
the bus), so a job's numbers through the service equal those of `feudalnav eval` step for step.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from services.agent_registry import agent_spec, make_agent
from services.agents import Agent, capabilities
from services.episodes import Episode
from services.metrics import EpisodeMetrics, episode_metrics, goal_trace
from services.nav_types import MAX_EPISODE_STEPS, Action, Observation
from services.states import HF_MODES
from sim_worker.world.env import HouseEnv


@dataclass(frozen=True)
class StepRecord:
    """The pose after an action (the first record is the start pose with action -1)."""

    x: float
    y: float
    yaw: float
    action: int
    collided: bool


@dataclass
class EpisodeRun:
    episode: Episode
    metrics: EpisodeMetrics
    trajectory: list[StepRecord]
    cancelled: bool = False
    agent_info: dict[str, Any] = field(default_factory=dict)
    # per-step goal-match confidence and within-1 m flags (services.metrics.goal_trace); None: the agent gives none
    goal_trace: dict[str, list[Any]] | None = None

    def result_dict(self) -> dict[str, Any]:
        """JSON-able result, what the service stores and `feudalnav eval` writes."""
        return {
            "scene_id": self.episode.scene_id,
            "episode_id": self.episode.episode_id,
            "episode_key": self.episode.key,
            "curvature": self.episode.curvature,
            "difficulty": self.episode.difficulty,
            "cancelled": self.cancelled,
            "metrics": self.metrics.as_dict(),
            "trajectory": [[r.x, r.y, r.yaw, r.action, int(r.collided)] for r in self.trajectory],
            "agent_info": self.agent_info,
            "goal_trace": self.goal_trace,
        }


def build_agent(name: str, options: Mapping[str, Any], env: HouseEnv, episode: Episode) -> Agent:
    """Privileged agents (the oracle) get the environment; all others are built from the registry."""
    if agent_spec(name).privileged:
        from sim_worker.evaluation.baselines import build_privileged_agent

        return build_privileged_agent(name, options, env, episode)
    return make_agent(name, options)


def run_episode(
    env: HouseEnv,
    episode: Episode,
    agent: Agent,
    *,
    seed: int,
    max_steps: int = MAX_EPISODE_STEPS,
    should_stop: Callable[[], bool] | None = None,
    on_step: Callable[[int, Observation], None] | None = None,
    hf_mode: str = "none",
    after_act: Callable[[int, Observation | None], None] | None = None,
    partner: Mapping[str, Any] | None = None,
) -> EpisodeRun:
    """Run `agent` from the episode's start until it stops or takes `max_steps` actions.

    NRNS counts every action, the final stop included; an episode that reaches the cap fails.
    `should_stop` is polled before each action (job cancelled); `on_step` sees each observation
    before the agent does (interventions, live views); `after_act` sees it again once the agent acted on it (frames
    kept with the agent's waypoint, sim_worker.service.frames). ``hf_mode`` "simulated" lets a SimulatedHuman nudge the
    agent (sim_worker.evaluation.simulated_human); its interventions end up in ``agent_info["interventions"]``. "human"
    interventions come from outside (the service forwards them); "none" runs the agent alone. ``partner``: the
    SimulatedHuman's parameters other than its defaults (services.partner_options: a job's `partner`, the benches' and
    `feudalnav eval`'s `--partner`).

    After each action the agent's ``last_goal_confidence`` (None, or no such capability: no confidence) is recorded with the
    distance to the goal of the pose the observation was taken at: the run's goal trace (AUC diagnostics).
    """
    if hf_mode not in HF_MODES:
        raise ValueError(f"hf_mode must be one of {HF_MODES}, got {hf_mode!r}")
    human = None
    if hf_mode == "simulated":
        from sim_worker.evaluation.simulated_human import SimulatedHuman

        human = SimulatedHuman(env, episode, agent, **(partner or {}))  # looks at poses and the landmark graph, never at images

    if env.house.name != episode.scene_id:
        raise ValueError(f"episode {episode.key} is for scene {episode.scene_id!r}, env holds {env.house.name!r}")
    goal_xy = (episode.goal.x, episode.goal.y)
    # Agents that ignore images (oracle, random) say so; rendering is most of a step's cost.
    caps = capabilities(agent)
    observes = caps.observes
    agent.reset(env.observe(episode.goal) if observes else None, seed=seed)  # type: ignore[arg-type]
    env.reset(episode.start)
    trajectory = [StepRecord(episode.start.x, episode.start.y, episode.start.yaw, -1, False)]
    path_length, collisions, steps, stopped, cancelled = 0.0, 0, 0, False, False
    confidences: list[float | None] = []
    seen_from: list[float] = []  # distance to the goal of the pose each step's observation was taken at
    while steps < max_steps:
        if should_stop is not None and should_stop():
            cancelled = True
            break
        obs = env.observe() if observes or on_step is not None else None
        if on_step is not None:
            on_step(steps, obs)  # type: ignore[arg-type]
        if human is not None:
            human.on_step(steps)
        seen_from.append(math.hypot(env.pose.x - goal_xy[0], env.pose.y - goal_xy[1]))
        action = Action.parse(agent.act(obs))  # type: ignore[arg-type]
        confidences.append(agent.last_goal_confidence if caps.goal_confidence else None)  # type: ignore[attr-defined]
        if after_act is not None:
            after_act(steps, obs)
        steps += 1
        if action == Action.STOP:
            stopped = True
            trajectory.append(StepRecord(env.pose.x, env.pose.y, env.pose.yaw, int(action), False))
            break
        out = env.step(action)
        path_length += out.moved
        collisions += int(out.collided)
        trajectory.append(StepRecord(out.pose.x, out.pose.y, out.pose.yaw, int(action), out.collided))
    metrics = _final_metrics(env, episode, trajectory, path_length=path_length, steps=steps, collisions=collisions,
                             stopped=stopped, max_steps=max_steps)
    agent_info = dict(agent.episode_info()) if caps.episode_info else {}  # type: ignore[attr-defined]
    if human is not None:
        agent_info["interventions"] = list(human.log)
    return EpisodeRun(episode, metrics, trajectory, cancelled, agent_info, goal_trace(confidences, seen_from))


def _final_metrics(env: HouseEnv, episode: Episode, trajectory: list[StepRecord], *, path_length: float, steps: int,
                   collisions: int, stopped: bool, max_steps: int) -> EpisodeMetrics:
    """The episode's metrics from where it ended, with the ground truth the agent never sees (geodesics)."""
    final, goal_xy = env.pose, (episode.goal.x, episode.goal.y)
    return episode_metrics(
        length_shortest=episode.length_shortest,
        path_length=path_length,
        euclidean_to_goal=math.hypot(final.x - goal_xy[0], final.y - goal_xy[1]),
        geodesic_to_goal=env.geodesic_to(goal_xy),
        geodesic_start_to_goal=episode.geodesic_distance,
        num_steps=steps,
        collisions=collisions,
        stopped=stopped,
        min_euclidean_to_goal=min(math.hypot(r.x - goal_xy[0], r.y - goal_xy[1]) for r in trajectory),
        max_steps=max_steps,
    )


def trajectory_from_dict(rows: list[list[float]]) -> list[StepRecord]:
    return [StepRecord(float(r[0]), float(r[1]), float(r[2]), int(r[3]), bool(r[4])) for r in rows]


__all__ = ["EpisodeRun", "StepRecord", "build_agent", "run_episode", "trajectory_from_dict"]
