"""POST /jobs refuses, at the door, variant options its agent cannot be built with: 422 naming the option and
the values it accepts (schemas in services/agent_options.py; tests/test_agent_options.py keeps them true)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from api.app import create_app
from services.agent_options import OptionError
from services import agent_registry
from services.agent_registry import Registry, agent_spec, agents
from services.agents import AgentSpec
from tests.test_api_support import TOKEN, api_settings, make_split

AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    settings = api_settings(tmp_path)
    make_split(settings.episodes_dir)
    with TestClient(create_app(settings)) as c:
        yield c


def post(client: TestClient, agent: str, variant: dict[str, Any]) -> Any:
    return client.post("/jobs", json={"agent": agent, "split": "test", "variant": variant}, headers=AUTH)


def test_an_agent_registered_without_options_refuses_any_option_with_422_not_500(
    client: TestClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    """An agent added to the registry with no options declared (it used to be a KeyError, a 500, here)."""
    plain = Registry({**agents(), "plain": AgentSpec("plain", "services.agents:RandomAgent", False, "no options")})
    monkeypatch.setattr(agent_registry, "registry", lambda: plain)
    response = post(client, "plain", {"stop_probability": 0.5})
    assert response.status_code == 422, response.text
    assert response.json()["detail"][0]["loc"] == ["body", "variant", "stop_probability"]
    assert "agent 'plain' has no option 'stop_probability'; its options are: none" in response.text
    assert post(client, "plain", {}).status_code == 201


@pytest.mark.parametrize(
    ("variant", "option", "accepts"),
    [
        ({"worker": "bogus"}, "worker", "one of ['classifier', 'det'], got 'bogus'"),
        ({"waynet_input": "depth"}, "waynet_input", "one of ['rgb', 'rgbd', '3rgbd']"),
        ({"matcher": 3}, "matcher", "one of ['learned', 'orb'], got 3 (integer)"),
        ({"mpm": "no"}, "mpm", "expected a boolean, got 'no' (string)"),
        ({"stop_steps": 0}, "stop_steps", "an integer >= 1, got 0"),
        ({"stop_steps": 2.5}, "stop_steps", "an integer >= 1, got 2.5 (number)"),
        ({"stop_steps": True}, "stop_steps", "an integer >= 1, got True (boolean)"),
        ({"alpha_m": 1.5}, "alpha_m", "a finite number in [0, 1] or null (the default), got 1.5"),
        ({"psi": None}, "psi", "a finite number in [0, 1], got null"),
        ({"home_stop_m": -0.1}, "home_stop_m", "a finite number >= 0, got -0.1"),
        ({"wrker": "det"}, "wrker", "agent 'feudalnav' has no option 'wrker'; its options are: alpha_k, alpha_m,"),
        ({"checkpoint": "/w"}, "checkpoint", "give the checkpoint as the job's own `checkpoint` field"),
    ],
)
def test_feudalnav_bad_options_are_refused_naming_the_option(
    client: TestClient, variant: dict[str, Any], option: str, accepts: str
) -> None:
    response = post(client, "feudalnav", variant)
    assert response.status_code == 422, response.text
    body = response.json()
    assert body["detail"] == [{"loc": ["body", "variant", option], "msg": body["detail"][0]["msg"], "type": "value_error"}]
    assert accepts in body["detail"][0]["msg"]
    assert body["message"].startswith(f"agent feudalnav: variant.{option}: ") and accepts in body["message"]
    assert client.get("/jobs").json() == []  # nothing stored


def test_every_bad_option_is_named_at_once(client: TestClient) -> None:
    response = post(client, "feudalnav", {"worker": "bogus", "stop_steps": 0, "mpm": False})
    assert response.status_code == 422
    assert [d["loc"][-1] for d in response.json()["detail"]] == ["worker", "stop_steps"]


def test_good_options_are_accepted_and_stored_as_given(client: TestClient) -> None:
    variant = {"worker": "det", "waynet_input": "3rgbd", "mpm": False, "alpha_k": None, "alpha_m": 1,
               "stop_steps": 3, "waypoint_hysteresis": 0.0, "threads": 1}
    response = post(client, "feudalnav", variant)
    assert response.status_code == 201, response.text
    assert response.json()["variant"] == variant
    assert post(client, "oracle", {"goal_radius": 1.1}).status_code == 201
    assert post(client, "random", {"stop_probability": 0}).status_code == 201
    assert post(client, "bc", {"stop_threshold": None, "threads": 1}).status_code == 201


@pytest.mark.parametrize(
    ("agent", "variant", "accepts"),
    [
        ("random", {"stop_probability": 2}, "stop_probability: expected a finite number in [0, 1], got 2"),
        ("random", {"x": "<b>"}, "agent 'random' has no option 'x'; its options are: stop_probability"),
        ("oracle", {"goal_radius": 0}, "goal_radius: expected a finite number > 0, got 0"),
        ("oracle", {"goal_radius": "far"}, "goal_radius: expected a finite number > 0, got 'far' (string)"),
        ("bc", {"stop_threshold": 1.5}, "stop_threshold: expected a finite number in [0, 1] or null (the default), got 1.5"),
        ("bc", {"mpm": False}, "agent 'bc' has no option 'mpm'; its options are: backend, stop_threshold, threads"),
    ],
)
def test_the_other_agents_are_checked_too(client: TestClient, agent: str, variant: dict[str, Any], accepts: str) -> None:
    response = post(client, agent, variant)
    assert response.status_code == 422 and accepts in response.json()["message"], response.text


def test_non_finite_numbers_are_refused() -> None:
    for value in (float("nan"), float("inf")):
        with pytest.raises(OptionError, match="waypoint_hysteresis: expected a finite number >= 0"):
            agent_spec("feudalnav").check_options({"waypoint_hysteresis": value})


def test_the_openapi_schema_documents_the_check(client: TestClient) -> None:
    post_jobs = client.get("/openapi.json").json()["paths"]["/jobs"]["post"]
    assert "gets 422 naming the option and the values it accepts" in post_jobs["description"]
