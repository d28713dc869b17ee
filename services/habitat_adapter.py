"""Agents written for habitat-lab's `Agent` interface, run unchanged (habitat-lab itself is not needed).

Such an agent has `reset()` and `act(observations)`, where `observations` is a dict with `rgb` (uint8 H x W x 3),
`depth` (float32 H x W x 1) and `imagegoal` (the goal view, uint8 H x W x 3), and returns an action: a name
(`"stop"`, `"move_forward"`, `"turn_left"`, `"turn_right"`), habitat's integer for it (the same 0..3 as
services.nav_types.Action), or a dict `{"action": name or integer}`. A package registers its factory in the
entry-point group `feudalnav.habitat_agents` (services.agent_registry wraps it in `HabitatAgent`); the factory
takes the job's options as keywords and may declare `options` as any factory does (docs/agents.md).

Depth is in metres, as this world's observations; a factory that declares `depth_normalized = True` gets habitat's
default instead, depth / 10 m in 0..1. habitat agents take no seed: `reset` seeds Python's and numpy's global
generators with the episode's seed, so a random habitat agent repeats its episodes exactly where one episode runs at
a time (`feudalnav eval`); episodes interleaved on one agent worker share those generators.
"""

from __future__ import annotations

import random
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from services.agents import FACTORY_ADAPTERS, Capabilities, described
from services.nav_types import DEPTH_MAX_M, Action, Observation

HABITAT_ENTRY_POINT_GROUP = "feudalnav.habitat_agents"


def parse_habitat_action(value: Any) -> Action:
    """A habitat agent's action as an Action; a ValueError says what it returned instead."""
    raw = value.get("action") if isinstance(value, Mapping) else value
    if isinstance(raw, (tuple, list)) and len(raw) == 1:  # habitat's {"action": ("move_forward",)} form
        raw = raw[0]
    if isinstance(raw, bool):
        raise ValueError(f"habitat agent returned {value!r}: expected an action name, 0..3 or {{'action': ...}}")
    if isinstance(raw, (int, np.integer)):
        return Action(int(raw)) if 0 <= int(raw) <= 3 else _bad(value)
    if isinstance(raw, str):
        try:
            return Action[raw.strip().upper()]
        except KeyError:
            pass
    return _bad(value)


def _bad(value: Any) -> Action:
    names = [a.name.lower() for a in Action]
    raise ValueError(f"habitat agent returned {value!r}: expected one of {names}, 0..3, or {{'action': one of them}}")


class HabitatAgent:
    """A habitat-lab style agent as a feudalnav Agent."""

    capabilities = Capabilities(observes=True)

    def __init__(self, inner: Any, depth_normalized: bool = False) -> None:
        for member in ("reset", "act"):
            if not callable(getattr(inner, member, None)):
                raise TypeError(f"habitat agent {type(inner).__name__} lacks {member}()")
        self.inner = inner
        self.depth_normalized = depth_normalized
        self._goal: np.ndarray | None = None

    def reset(self, goal: Observation, *, seed: int) -> None:
        random.seed(seed)
        np.random.seed(seed % 2**32)
        self._goal = goal.rgb
        self.inner.reset()

    def act(self, observation: Observation) -> Action:
        depth = observation.depth[..., None]
        if self.depth_normalized:
            depth = depth / np.float32(DEPTH_MAX_M)
        return parse_habitat_action(self.inner.act({"rgb": observation.rgb, "depth": depth, "imagegoal": self._goal}))


class HabitatFactory:
    """A habitat agent's factory, building HabitatAgents; it keeps the inner factory's declarations."""

    capabilities = HabitatAgent.capabilities

    def __init__(self, inner: Callable[..., Any]) -> None:
        self.inner = inner
        self.options = getattr(inner, "options", ())
        self.description = described(inner)

    def __call__(self, **options: Any) -> HabitatAgent:
        return HabitatAgent(self.inner(**options), depth_normalized=bool(getattr(self.inner, "depth_normalized", False)))


FACTORY_ADAPTERS["habitat"] = HabitatFactory
