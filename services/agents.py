"""The agent interface every navigator implements, the registry of agents by name, and the random baseline.

An agent sees only observations (never ground truth). Privileged baselines (the oracle) live on the sim
side and are marked here so that a job can name them; the registry resolves factories by module path so
that this room imports neither torch nor pybullet.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from services.nav_types import Action, Observation


@runtime_checkable
class Agent(Protocol):
    """One navigator instance serving one episode at a time."""

    def reset(self, goal: Observation, *, seed: int) -> None:
        """Start an episode towards the goal image; `seed` makes any randomness reproducible."""

    def act(self, observation: Observation) -> Action:
        """Choose the next action from the current observation."""


# An agent class may set `uses_observations = False` (it ignores images): the episode loop then skips
# rendering and passes None, which changes no action and no metric.


@dataclass(frozen=True)
class AgentSpec:
    name: str
    factory: str  # "module:callable" taking keyword options and returning an Agent
    privileged: bool  # needs ground truth: runs inside the sim worker, never on an agent worker
    description: str


AGENTS: dict[str, AgentSpec] = {
    spec.name: spec
    for spec in (
        AgentSpec("random", "services.agents:RandomAgent", False, "uniform over forward/left/right, stops at random"),
        AgentSpec("oracle", "sim_worker.evaluation.baselines:OracleAgent", True, "shortest-path follower, stops at the goal"),
        AgentSpec("feudalnav", "agent_worker.feudalnav.agent:make_agent", False, "FeudalNav (paper), variant flags apply"),
        AgentSpec("bc", "agent_worker.bc.agent:make_agent", False,
                  "behaviour cloning (paper's BC w/ ResNet + GRU), trained by feudalnav train on the same demonstrations"),
    )
}


def agent_spec(name: str) -> AgentSpec:
    try:
        return AGENTS[name]
    except KeyError:
        raise ValueError(f"unknown agent {name!r}: expected one of {sorted(AGENTS)}") from None


def resolve_factory(name: str) -> Any:
    """The callable that builds agent `name` (imports its room only now)."""
    module_name, _, attr = agent_spec(name).factory.partition(":")
    return getattr(importlib.import_module(module_name), attr)


def make_agent(name: str, options: Mapping[str, Any] | None = None) -> Agent:
    spec = agent_spec(name)
    if spec.privileged:
        raise ValueError(f"agent {name!r} needs ground truth and is built by the sim side, not make_agent")
    return resolve_factory(name)(**dict(options or {}))


class RandomAgent:
    """NRNS-style random baseline: uniform over the three motion actions, stop with small probability."""

    uses_observations = False

    def __init__(self, stop_probability: float = 0.01) -> None:
        if not 0.0 <= stop_probability <= 1.0:
            raise ValueError(f"stop_probability must be in [0, 1], got {stop_probability}")
        self.stop_probability = stop_probability
        self._rng = np.random.default_rng(0)

    def reset(self, goal: Observation, *, seed: int) -> None:
        self._rng = np.random.default_rng(seed)

    def act(self, observation: Observation) -> Action:
        if self._rng.random() < self.stop_probability:
            return Action.STOP
        return (Action.MOVE_FORWARD, Action.TURN_LEFT, Action.TURN_RIGHT)[int(self._rng.integers(3))]
