"""The agent registry (services.agent_registry): agents found by name in the entry-point group `feudalnav.agents`,
the built-ins registered the same way; a plugin that cannot be served is named with why, never a traceback."""

from __future__ import annotations

import sys
import textwrap
import tomllib
from importlib import metadata
from pathlib import Path

import pytest

from services.agent_options import OptionSpec
from services.agent_registry import (
    ENTRY_POINT_GROUP,
    UnknownAgent,
    build_registry,
    registry,
    spec_from_entry_point,
)
from services.agents import AgentSpec, RandomAgent
from services.builtin_agents import BUILTIN_AGENTS

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def plugin_modules(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """Importable modules standing in for installed plugins."""
    (tmp_path / "good_plugin.py").write_text(textwrap.dedent('''
        from services.agents import Action, Capabilities, OptionSpec

        class Spinner:
            """turns left forever"""
            capabilities = Capabilities(observes=False)
            options = (OptionSpec("turns", int, 3, "turns before stopping", minimum=1),)

            def __init__(self, turns=3):
                self.turns = turns

            def reset(self, goal, *, seed):
                self.left = self.turns

            def act(self, observation):
                self.left -= 1
                return Action.TURN_LEFT if self.left >= 0 else Action.STOP

        def make_plain(**options):
            return Spinner(**options)

        not_callable = 42
    '''))
    (tmp_path / "broken_plugin.py").write_text("import a_module_that_does_not_exist\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    yield tmp_path
    for name in ("good_plugin", "broken_plugin"):
        sys.modules.pop(name, None)


def ep(name: str, value: str) -> metadata.EntryPoint:
    return metadata.EntryPoint(name, value, ENTRY_POINT_GROUP)


def test_the_built_ins_are_registered_as_entry_points_of_this_project() -> None:
    """pyproject.toml names each built-in's AgentSpec, and the installed distribution serves them from there."""
    declared = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["entry-points"][ENTRY_POINT_GROUP]
    assert declared == {name: f"services.builtin_agents:{name.upper()}" for name in BUILTIN_AGENTS}
    reg = registry()
    assert reg.problems == {}
    for name, spec in BUILTIN_AGENTS.items():
        assert reg.specs[name].factory == spec.factory and reg.specs[name].options == spec.options
        assert reg.specs[name].distribution == "feudalnav"


def test_a_plugin_class_is_served_with_its_declared_options_and_description(plugin_modules: Path) -> None:
    reg = build_registry([ep("spinner", "good_plugin:Spinner")])
    spec = reg.specs["spinner"]
    assert spec.description == "turns left forever" and not spec.privileged
    assert [o.name for o in spec.options] == ["turns"]
    agent = spec(turns=1)
    agent.reset(None, seed=0)
    assert [int(agent.act(None)) for _ in range(2)] == [2, 0]
    assert set(BUILTIN_AGENTS) <= set(reg.specs)  # a source tree run without pip install still has the built-ins


def test_a_factory_function_without_declarations_takes_no_options(plugin_modules: Path) -> None:
    spec = build_registry([ep("plain", "good_plugin:make_plain")]).specs["plain"]
    assert spec.options == () and spec.description == ""
    with pytest.raises(Exception, match="has no option 'turns'"):
        spec.check_options({"turns": 2})


@pytest.mark.parametrize(
    ("name", "value", "why"),
    [
        ("broken", "broken_plugin:Agent", "cannot be loaded: ModuleNotFoundError: No module named 'a_module_that_does_not_exist'"),
        ("nothing", "good_plugin:not_callable", "is a int, not a factory"),
        ("random", "good_plugin:Spinner", "'random' is a built-in agent's name"),
        ("Bad Name", "good_plugin:Spinner", "the name must match"),
    ],
)
def test_a_plugin_that_cannot_be_served_is_named_with_why(plugin_modules: Path, name: str, value: str, why: str) -> None:
    reg = build_registry([ep(name, value)])
    assert len(reg.problems) == 1
    label, text = next(iter(reg.problems.items()))
    assert label.startswith(name) and why in text, text
    assert reg.specs["random"] is BUILTIN_AGENTS["random"]  # a built-in's name stays the built-in's


def test_naming_a_broken_plugin_gives_its_reason(plugin_modules: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from services import agent_registry

    reg = build_registry([ep("broken", "broken_plugin:Agent")])
    monkeypatch.setattr(agent_registry, "registry", lambda: reg)
    with pytest.raises(UnknownAgent, match="cannot be loaded: .*a_module_that_does_not_exist"):
        agent_registry.agent_spec("broken")
    with pytest.raises(UnknownAgent, match=r"unknown agent 'nope': expected one of \['bc', 'feudalnav', 'oracle', 'random'\]"):
        agent_registry.agent_spec("nope")


def test_two_packages_registering_one_name_serve_neither(plugin_modules: Path) -> None:
    reg = build_registry([ep("spin", "good_plugin:Spinner"), ep("spin", "good_plugin:make_plain")])
    assert "spin" not in reg.specs
    assert "registered twice" in reg.broken["spin"] and "uninstall one" in reg.broken["spin"]


@pytest.mark.parametrize(
    ("options", "why"),
    [
        ((OptionSpec("x", list, [], "a list"),), "type must be one of bool, int, float, str"),
        ((OptionSpec("x", int, 0, "bounded", minimum=1),), "its default 0 is refused by its own spec"),
        ((OptionSpec("x", int, 1, ""), OptionSpec("x", int, 1, "")), "a name must be a unique Python identifier"),
        ((OptionSpec("checkpoint", str, "", ""),), "other than 'checkpoint'"),
        ((OptionSpec("x", int, 1, "", choices=("a",)),), "choices are for str options"),
        ("turns", "options[0] must be a services.agents.OptionSpec, got str"),
    ],
)
def test_bad_option_declarations_are_refused_when_the_plugin_loads(options: object, why: str) -> None:
    class Declared(RandomAgent):
        pass

    Declared.options = options  # type: ignore[assignment]
    with pytest.raises(ValueError, match=why.replace("[", r"\[").replace("]", r"\]").replace("(", r"\(")):
        spec_from_entry_point("declared", "m:Declared", Declared)


def test_bad_capabilities_and_privileged_plugins_are_refused() -> None:
    class Caps(RandomAgent):
        capabilities = {"observes": False}  # type: ignore[assignment]

    with pytest.raises(ValueError, match="must be a services.agents.Capabilities, got dict"):
        spec_from_entry_point("caps", "m:Caps", Caps)
    spec = AgentSpec("peeker", "m:Peeker", True, "wants ground truth")
    with pytest.raises(ValueError, match="privileged agents run inside the sim worker"):
        spec_from_entry_point("peeker", "m:peeker", spec, "someone-else", "1.0")


def test_a_factory_functions_capabilities_are_its_agents(plugin_modules: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A function that declares capabilities builds agents that carry them (an outside package's agent that ignores
    images was sent none at describe but asked for them at reset, before)."""
    from services import agent_registry

    (plugin_modules / "function_plugin.py").write_text(textwrap.dedent('''
        from services.agents import Action, Capabilities

        class Plain:
            def reset(self, goal, *, seed):
                pass
            def act(self, observation):
                return Action.STOP

        class Claims(Plain):
            capabilities = Capabilities(observes=True)

        def make():
            return Plain()
        make.capabilities = Capabilities(observes=False)

        def make_claims():
            return Claims()
        make_claims.capabilities = Capabilities(observes=False)
    '''))
    try:
        reg = build_registry([ep("blind", "function_plugin:make"), ep("claims", "function_plugin:make_claims")])
        monkeypatch.setattr(agent_registry, "registry", lambda: reg)
        agent = agent_registry.make_agent("blind")
        assert agent_registry.capabilities(agent).observes is False
        with pytest.raises(TypeError, match="the Claims it builds declares .*observes=True.*its factory .*observes=False"):
            agent_registry.make_agent("claims")
    finally:
        sys.modules.pop("function_plugin", None)
