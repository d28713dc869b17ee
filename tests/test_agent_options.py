"""The option schemas the api checks jobs against (services/agent_options.py) agree with the classes that take
the options: FeudalNav's AgentOptions, the BC baseline's BcOptions, the random baseline, the oracle. Same names,
types, defaults, allowed values; every value the schema accepts builds the options, and every value the classes
refuse the schema refuses."""

from __future__ import annotations

import dataclasses
import inspect
import typing
from typing import Any

import pytest

from agent_worker.bc import agent as bc_agent
from agent_worker.feudalnav import options as feudalnav
from agent_worker.nn.backends import BACKENDS
from agent_worker.nn.waynet import INPUTS
from services.agent_options import OptionSpec
from services.agent_registry import agent_spec
from services.agents import RandomAgent
from services.nav_types import Pose
from sim_worker.evaluation.baselines import OracleAgent, build_privileged_agent
from sim_worker.world.env import HouseEnv
from tests.house_fixtures import apartment
from tests.test_runner import StubCamera, _episode

FEUDALNAV_CHOICES = {"waynet_input": INPUTS, "worker": feudalnav.WORKERS, "matcher": feudalnav.MATCHERS, "backend": BACKENDS}


def annotation(spec: OptionSpec) -> Any:
    return spec.type | None if spec.nullable else spec.type


def probes(spec: OptionSpec) -> tuple[list[Any], list[Any]]:
    """Values the schema accepts and values it refuses, at the edges of what it allows."""
    if spec.choices is not None:
        return list(spec.choices), [spec.choices[0] + "x", ""]
    if spec.type is bool:
        return [True, False], []
    good: list[Any] = [spec.default] + ([None] if spec.nullable else [])
    bad: list[Any] = []
    step = 1 if spec.type is int else 1e-6
    if spec.minimum is not None:
        good += [spec.minimum + step] + ([] if spec.exclusive_minimum else [spec.minimum])
        bad += [spec.minimum] if spec.exclusive_minimum else [spec.minimum - step]
    if spec.maximum is not None:
        good.append(spec.maximum)
        bad.append(spec.maximum + step)
    if spec.minimum is None and spec.maximum is None:
        good += [-1000, 1000] if spec.type is int else [-1000.0, 1000.0]
    return [spec.type(v) if v is not None else v for v in good], bad


def test_feudalnav_schema_has_the_fields_types_defaults_and_choices_of_agent_options() -> None:
    specs = agent_spec("feudalnav").option_specs()
    fields = {f.name: f for f in dataclasses.fields(feudalnav.AgentOptions)}
    hints = typing.get_type_hints(feudalnav.AgentOptions)
    assert set(specs) == set(fields) - {"checkpoint"}  # the checkpoint is the job's own field
    for name, spec in specs.items():
        assert hints[name] == annotation(spec), name
        assert fields[name].default == spec.default, name
        assert spec.choices == FEUDALNAV_CHOICES.get(name), name


@pytest.mark.parametrize("name", sorted(agent_spec("feudalnav").option_specs()))
def test_feudalnav_schema_accepts_what_agent_options_accepts(name: str) -> None:
    spec = agent_spec("feudalnav").option_specs()[name]
    good, bad = probes(spec)
    for value in good:
        assert spec.problem(value) is None, (name, value)
        feudalnav.AgentOptions(**{name: value})
    for value in bad:
        assert spec.problem(value) is not None, (name, value)
        with pytest.raises(ValueError, match=name):
            feudalnav.AgentOptions(**{name: value})


@pytest.mark.parametrize("name", sorted(agent_spec("bc").option_specs()))
def test_bc_schema_matches_bc_options_and_accepts_what_they_accept(name: str) -> None:
    specs = agent_spec("bc").option_specs()
    fields = {f.name: f for f in dataclasses.fields(bc_agent.BcOptions)}
    assert set(specs) == set(fields) - {"checkpoint"}  # the checkpoint is the job's own field
    spec = specs[name]
    assert typing.get_type_hints(bc_agent.BcOptions)[name] == annotation(spec) and fields[name].default == spec.default
    good, bad = probes(spec)
    for value in good:
        assert spec.problem(value) is None, (name, value)
        bc_agent.BcOptions(**{name: value})
    for value in [*bad, "x", True] if spec.type is not bool else bad:
        assert spec.problem(value) is not None, (name, value)
        with pytest.raises(ValueError, match=name):
            bc_agent.BcOptions(**{name: value})


def test_random_and_oracle_schemas_match_their_constructors() -> None:
    for cls, agent, skip in ((RandomAgent, "random", {"self"}), (OracleAgent, "oracle", {"self", "env", "episode"})):
        params = {n: p for n, p in inspect.signature(cls.__init__).parameters.items() if n not in skip}
        hints = typing.get_type_hints(cls.__init__)
        specs = agent_spec(agent).option_specs()
        assert set(specs) == set(params), agent
        for name, spec in specs.items():
            assert params[name].default == spec.default and hints[name] == annotation(spec), (agent, name)
    good, bad = probes(agent_spec("random").option_specs()["stop_probability"])
    for value in good:
        RandomAgent(stop_probability=value)
    for value in bad:
        with pytest.raises(ValueError, match="stop_probability"):
            RandomAgent(stop_probability=value)


def test_oracle_refuses_what_its_schema_refuses() -> None:
    env = HouseEnv(apartment(), camera=StubCamera())
    episode = _episode(env, Pose(1.0, 4.0, 0.0), (10.5, 3.2))
    good, bad = probes(agent_spec("oracle").option_specs()["goal_radius"])
    for value in good:
        build_privileged_agent("oracle", {"goal_radius": value}, env, episode)
    for value in bad:
        with pytest.raises(ValueError, match="goal_radius"):
            build_privileged_agent("oracle", {"goal_radius": value}, env, episode)
    with pytest.raises(ValueError, match="unknown option"):
        build_privileged_agent("oracle", {"radius": 1.0}, env, episode)


@pytest.mark.parametrize(("options", "message"), [
    ({"mpm": "no"}, "mpm must be true or false"),
    ({"waypoint_hysteresis": float("nan")}, "waypoint_hysteresis must be a finite number"),
    ({"stop_steps": True}, "stop_steps must be an integer"),
    ({"alpha_m": "high"}, "alpha_m must be a finite number or None"),
    ({"stop_depth_m": -1.0}, "stop_depth_m must be >= 0"),
])
def test_agent_options_refuse_wrong_types_and_non_finite_numbers(options: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        feudalnav.AgentOptions(**options)
