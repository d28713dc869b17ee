"""The agent interface every navigator implements (docs/agents.md), an agent's spec, and the random baseline.

An agent sees only observations (never ground truth). `Agent` is the interface: `reset` and `act`, and the
optional capabilities an agent declares (`Capabilities`). Agents are found by name in services.agent_registry.
"""

from __future__ import annotations

import importlib
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from services.agent_options import RANDOM_OPTIONS, OptionSpec, check_options
from services.nav_types import Action, Observation


# the version of this interface (docs/agents.md): a change that breaks an agent written for it raises it
INTERFACE_VERSION = 1


@runtime_checkable
class Agent(Protocol):
    """One navigator instance serving one episode at a time: the two methods every agent has.

    What else an agent offers it declares in a class (or instance) attribute ``capabilities``
    (`Capabilities`); the episode loop, the sim worker and the agent worker read that declaration, and use the
    members it promises, never members they guess at. An agent that declares nothing observes images and offers
    nothing more.
    """

    def reset(self, goal: Observation, *, seed: int) -> None:
        """Start an episode towards the goal image; `seed` makes any randomness reproducible."""

    def act(self, observation: Observation) -> Action:
        """Choose the next action from the current observation."""


@dataclass(frozen=True)
class Capabilities:
    """What an agent offers beyond `reset` / `act`; each flag promises the members named beside it."""

    observes: bool = True  # False: it ignores images; reset and act get None, and the loop renders nothing for it
    goal_confidence: bool = False  # `last_goal_confidence`: float | None, the goal-match confidence behind the last act
    waypoint: bool = False  # `last_waypoint`: (x, y) in 0..1 of the image | None, the waypoint behind the last act
    landmarks: bool = False  # `landmark_view()` -> ({node: (x, y) m, dead-reckoned, in the order made}, current | None) and
    #                          `landmark_steps()` -> {node: the step that made it}: the human partner's graph
    interventions: bool = False  # `intervene(intervention: dict)`: a partner's click (node_id, kind toward | away)
    episode_info: bool = False  # `episode_info()` -> dict of per-episode diagnostics, read when the episode ends
    batched: bool = False  # `act_batch(agents, observations) -> actions` on the class: one call for many episodes


CAPABILITY_MEMBERS: dict[str, tuple[str, ...]] = {
    "goal_confidence": ("last_goal_confidence",),
    "waypoint": ("last_waypoint",),
    "landmarks": ("landmark_view", "landmark_steps"),
    "interventions": ("intervene",),
    "episode_info": ("episode_info",),
    "batched": ("act_batch",),
}
NO_CAPABILITIES = Capabilities()


def capabilities(agent: object) -> Capabilities:
    """The capabilities an agent (or its class, or its factory) declares; the defaults where it declares none."""
    declared = getattr(agent, "capabilities", NO_CAPABILITIES)
    if not isinstance(declared, Capabilities):
        raise TypeError(f"{agent!r}: `capabilities` must be a services.agents.Capabilities, got {type(declared).__name__}")
    return declared


def reported_confidence(agent: object) -> float | None:
    """The agent's ``last_goal_confidence`` where it declares the goal_confidence capability and it is a finite number
    (not a bool); None otherwise: what step replies, live views and the simulated partner read."""
    value = getattr(agent, "last_goal_confidence", None) if capabilities(agent).goal_confidence else None
    if value is None or isinstance(value, bool):
        return None
    try:
        value = float(value)
    except (TypeError, ValueError):
        return None
    return value if math.isfinite(value) else None


def check_agent(agent: object) -> Capabilities:
    """An agent's capabilities, after checking that it has `reset` / `act` and every member they promise; a
    TypeError names what is missing (a plugin's author sees it when the agent is first built)."""
    missing = [m for m in ("reset", "act") if not callable(getattr(agent, m, None))]
    caps = capabilities(agent)
    for flag, members in CAPABILITY_MEMBERS.items():
        if getattr(caps, flag):
            missing += [f"{m} (for {flag})" for m in members if not hasattr(agent, m)]
    if missing:
        name = agent.__name__ if isinstance(agent, type) else type(agent).__name__
        raise TypeError(f"agent {name} lacks {', '.join(missing)}")
    return caps


def import_target(path: str) -> Any:
    """The object a "module:attr.attr" path names (an entry point's value), its module imported now."""
    module_name, _, attr = path.partition(":")
    target: Any = importlib.import_module(module_name)
    for part in attr.split("."):
        target = getattr(target, part)
    return target


def described(factory: Any) -> str:
    """A factory's `description`, else the first line of its docstring ('' without either)."""
    text = getattr(factory, "description", None)
    if isinstance(text, str):
        return text
    return ((getattr(factory, "__doc__", None) or "").strip().splitlines() or [""])[0]


# factory wrappers by AgentSpec.interface, for agents written to another interface (services.habitat_adapter adds
# "habitat" when imported, as services.agent_registry does)
FACTORY_ADAPTERS: dict[str, Callable[[Any], Any]] = {}


@dataclass(frozen=True)
class AgentSpec:
    """An agent as the registry knows it (services.agent_registry): how to build it and what it declares.

    The built-ins are AgentSpecs named by the entry points of this project's pyproject.toml, their factories
    given as strings so that the api, which must import neither torch nor pybullet, can read their options
    without importing them. A plugin's entry point may name an AgentSpec too, or just its factory.
    """

    name: str
    factory: str  # "module:callable" taking keyword options and returning an Agent
    privileged: bool  # needs ground truth: runs inside the sim worker, never on an agent worker
    description: str
    options: tuple[OptionSpec, ...] = ()  # what a job's `variant` may set; POST /jobs refuses anything else (422)
    version: str | None = None  # the version of the distribution that registers it (the registry sets it)
    distribution: str | None = None  # the distribution that registers it
    interface: str = "feudalnav"  # "habitat": the factory builds habitat-lab style agents (services.habitat_adapter)
    # "module:callable" (checkpoint: str | None) -> str | None: the digest of the weights it would load, without
    # importing the agent (its agent workers announce the default's); None: it has no weights to tell apart
    digest: str | None = None

    def checkpoint_digest(self, checkpoint: str | None = None) -> str | None:
        """The digest of the weights this agent loads from `checkpoint` (None: its default ones), if it tells one."""
        if self.digest is None:
            return None
        value = import_target(self.digest)(checkpoint)
        return None if value is None else str(value)

    def option_specs(self) -> dict[str, OptionSpec]:
        return {spec.name: spec for spec in self.options}

    def check_options(self, options: Mapping[str, Any]) -> None:
        """OptionError naming every option this agent cannot be built with."""
        check_options(self.name, self.option_specs(), options)

    def resolve(self) -> Any:
        """The callable that builds this agent (imports its module only now)."""
        target = import_target(self.factory)
        if self.interface == "feudalnav":
            return target
        adapter = FACTORY_ADAPTERS.get(self.interface)
        if adapter is None:
            raise ValueError(f"agent {self.name!r}: no adapter for agents of the {self.interface!r} interface")
        return adapter(target)

    def __call__(self, **options: Any) -> Any:
        """An agent built with `options` (an AgentSpec is itself an entry point's factory)."""
        return self.resolve()(**options)


class RandomAgent:
    """NRNS-style random baseline: uniform over the three motion actions, stop with small probability."""

    capabilities = Capabilities(observes=False)
    options = RANDOM_OPTIONS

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


# what a plugin needs, from one module (docs/agents.md)
__all__ = ["INTERFACE_VERSION", "Action", "Agent", "AgentSpec", "CAPABILITY_MEMBERS", "Capabilities", "Observation", "OptionSpec", "RandomAgent",
           "capabilities", "check_agent"]
