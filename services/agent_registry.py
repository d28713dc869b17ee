"""Agents found by name: every entry point of the group `feudalnav.agents` in the installed distributions.

An entry point's value is ``module:factory`` (docs/agents.md). The factory takes the agent's options as keywords
and returns an Agent (services.agents); what it declares as attributes is the agent's spec:

- ``options``: a sequence of services.agents.OptionSpec, what a job's ``variant`` may set (none: it takes none);
- ``capabilities``: a services.agents.Capabilities (on a class, or on the factory function);
- ``description``: a line of text (else the first line of its docstring);
- ``checkpoint_digest(checkpoint)``: the digest of the weights it loads from a checkpoint (None: its default ones),
  which its agent workers announce, so that results of different weights are told apart.

An entry point of the group `feudalnav.habitat_agents` names the factory of habitat-lab style agents instead,
run through services.habitat_adapter. An entry point may instead name an AgentSpec (this project's own four do, services.builtin_agents: their
factories import torch or pybullet, which the api must not, so a spec names its factory as a string imported
only when an agent is built). The registry is read once per process (`registry`; `refresh` reads it again).

A plugin that fails to load, declares bad options or takes a name already taken is not served; the registry
keeps why (`Registry.problems`), `feudalnav agents` lists it, and naming that agent gives the reason, never a
traceback. A built-in's name stays the built-in's.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, replace
from importlib import metadata
from typing import Any

from services.agent_options import AGENT_NAME_PATTERN, TYPE_NAMES, OptionSpec, option_json
from services.agents import Agent, AgentSpec, Capabilities, capabilities, check_agent, described
from services.builtin_agents import BUILTIN_AGENTS
from services.habitat_adapter import HABITAT_ENTRY_POINT_GROUP, HabitatFactory

log = logging.getLogger(__name__)

ENTRY_POINT_GROUP = "feudalnav.agents"
PROJECT_DISTRIBUTION = "feudalnav"
NAME_PATTERN = AGENT_NAME_PATTERN


class UnknownAgent(ValueError):
    """No agent of that name is registered (or the one registered could not be loaded: the text says why)."""


@dataclass(frozen=True)
class Registry:
    specs: dict[str, AgentSpec]  # the agents served, by name
    problems: dict[str, str] = field(default_factory=dict)  # entry points not served ("name (distribution)") -> why
    broken: dict[str, str] = field(default_factory=dict)  # names no agent is served under because of a problem -> why


def _distribution(ep: metadata.EntryPoint) -> tuple[str | None, str | None]:
    dist = getattr(ep, "dist", None)
    if dist is None:
        return None, None
    return dist.metadata["Name"], dist.version


def check_option_specs(name: str, options: Any) -> tuple[OptionSpec, ...]:
    """A factory's declared options, each checked (type, default); a ValueError names the first one at fault."""
    try:
        specs = tuple(options)
    except TypeError:
        raise ValueError(f"`options` must be a sequence of services.agents.OptionSpec, got {type(options).__name__}") from None
    seen: set[str] = set()
    for i, spec in enumerate(specs):
        if not isinstance(spec, OptionSpec):
            raise ValueError(f"options[{i}] must be a services.agents.OptionSpec, got {type(spec).__name__}")
        if spec.type not in TYPE_NAMES:
            raise ValueError(f"option {spec.name!r}: type must be one of bool, int, float, str, got {spec.type!r}")
        if spec.name in seen or spec.name == "checkpoint" or not spec.name.isidentifier():
            raise ValueError(f"option {spec.name!r}: a name must be a unique Python identifier other than 'checkpoint'")
        seen.add(spec.name)
        if spec.choices is not None and (spec.type is not str or not spec.choices):
            raise ValueError(f"option {spec.name!r}: choices are for str options, and must not be empty")
        if (why := spec.problem(spec.default)) is not None:
            raise ValueError(f"option {spec.name!r}: its default {spec.default!r} is refused by its own spec ({why})")
    return specs


def spec_from_entry_point(name: str, value: str, loaded: Any, distribution: str | None = None,
                          version: str | None = None) -> AgentSpec:
    """The AgentSpec of an entry point's loaded object; a ValueError says what is wrong with it."""
    if isinstance(loaded, AgentSpec):
        if loaded.name != name:
            raise ValueError(f"entry point {name!r} names the AgentSpec of agent {loaded.name!r}")
        if loaded.privileged and distribution != PROJECT_DISTRIBUTION:
            raise ValueError("privileged agents run inside the sim worker, which builds only this project's own (the oracle)")
        check_option_specs(name, loaded.options)
        return replace(loaded, version=version, distribution=distribution)
    if not callable(loaded):
        raise ValueError(f"{value} is a {type(loaded).__name__}, not a factory (a callable returning an agent)")
    try:
        capabilities(loaded)
    except TypeError as err:
        raise ValueError(str(err)) from None
    options = check_option_specs(name, getattr(loaded, "options", ()))
    description = described(loaded)
    digest = f"{value}.checkpoint_digest" if callable(getattr(loaded, "checkpoint_digest", None)) else None
    return AgentSpec(name, value, False, description, options, version=version, distribution=distribution, digest=digest)


def build_registry(entry_points: Iterable[metadata.EntryPoint], habitat_entry_points: Iterable[metadata.EntryPoint] = ()) -> Registry:
    """The registry of these entry points and of the habitat-style ones (services.habitat_adapter), plus any
    built-in the project's own entry points lack (a source tree run without `pip install`)."""
    specs: dict[str, AgentSpec] = {}
    problems: dict[str, str] = {}
    broken: dict[str, str] = {}
    tagged = [(ep, False) for ep in entry_points] + [(ep, True) for ep in habitat_entry_points]
    for ep, habitat in tagged:
        dist, version = _distribution(ep)
        label = f"{ep.name} ({dist or 'unknown distribution'})"
        if not NAME_PATTERN.match(ep.name):
            problems[label] = f"the name must match {NAME_PATTERN.pattern}"
            continue
        if ep.name in BUILTIN_AGENTS and dist != PROJECT_DISTRIBUTION:
            problems[label] = f"{ep.name!r} is a built-in agent's name: register the agent under another name"
            continue
        try:
            loaded = ep.load()
            if habitat:
                spec = replace(spec_from_entry_point(ep.name, ep.value, HabitatFactory(loaded), dist, version), interface="habitat")
            else:
                spec = spec_from_entry_point(ep.name, ep.value, loaded, dist, version)
        except Exception as err:  # a plugin's import error must not take the api or a worker down
            problems[label] = f"{ep.value} cannot be loaded: {type(err).__name__}: {err}"
            broken.setdefault(ep.name, f"agent {ep.name!r} of {dist or 'an unknown distribution'}: {problems[label]}")
            continue
        other = specs.get(ep.name)
        if other is not None and other.factory != spec.factory:
            why = f"registered twice, by {other.distribution} ({other.factory}) and {dist} ({spec.factory})"
            problems[label] = why
            broken[ep.name] = f"agent {ep.name!r} is {why}: uninstall one"
            continue
        specs[ep.name] = spec
    for name in broken:
        specs.pop(name, None)
    for name, spec in BUILTIN_AGENTS.items():
        specs.setdefault(name, spec)
    for label, why in problems.items():
        log.warning("agent plugin %s not served: %s", label, why)
    return Registry(dict(sorted(specs.items())), problems, broken)


@functools.cache
def registry() -> Registry:
    """The agents of the installed distributions, read once per process."""
    return build_registry(metadata.entry_points(group=ENTRY_POINT_GROUP), metadata.entry_points(group=HABITAT_ENTRY_POINT_GROUP))


def refresh() -> Registry:
    """Read the entry points again (a package installed while this process runs)."""
    registry.cache_clear()
    return registry()


def agents() -> dict[str, AgentSpec]:
    """The agents served, by name."""
    return registry().specs


def agent_spec(name: str) -> AgentSpec:
    reg = registry()
    spec = reg.specs.get(name)
    if spec is not None:
        return spec
    if name in reg.broken:
        raise UnknownAgent(reg.broken[name])
    raise UnknownAgent(f"unknown agent {name!r}: expected one of {sorted(reg.specs)} (an installed package registers more "
                       f"in the entry-point group {ENTRY_POINT_GROUP!r}; `feudalnav agents` lists them)")


def resolve_factory(name: str) -> Any:
    """The callable that builds agent `name` (imports its module only now)."""
    return agent_spec(name).resolve()


def make_agent(name: str, options: Mapping[str, Any] | None = None) -> Agent:
    """Agent `name` built with `options`, its interface checked (check_agent)."""
    spec = agent_spec(name)
    if spec.privileged:
        raise ValueError(f"agent {name!r} needs ground truth and is built by the sim side, not make_agent")
    factory = spec.resolve()
    agent = factory(**dict(options or {}))
    declared = capabilities(factory)
    if not hasattr(agent, "capabilities"):
        # a factory function's declaration is its agents' (the agent worker reads the factory's to answer describe)
        try:
            agent.capabilities = declared
        except AttributeError:
            raise TypeError(f"agent {name}: its factory declares capabilities, which its {type(agent).__name__} cannot carry "
                            "(declare `capabilities` on the agent's class)") from None
    elif getattr(factory, "capabilities", None) is not None and capabilities(agent) != declared:
        raise TypeError(f"agent {name}: the {type(agent).__name__} it builds declares {capabilities(agent)}, its factory {declared}")
    check_agent(agent)
    return agent  # type: ignore[no-any-return]


def spec_json(spec: AgentSpec, caps: Capabilities | None = None) -> dict[str, Any]:
    """An agent's spec as JSON data (`feudalnav agents --json`, GET /agents); `caps`: its capabilities where the
    caller has read them (the api never imports an agent's factory: it learns them from the workers)."""
    return {"name": spec.name, "description": spec.description, "privileged": spec.privileged,
            "distribution": spec.distribution, "version": spec.version,
            "options": [option_json(o) for o in spec.options],
            "capabilities": dataclasses.asdict(caps) if caps is not None else None}
