"""The agent interface (services.agents): `reset` / `act`, and the capabilities an agent declares and must honour."""

from __future__ import annotations

import pytest

from services.agents import CAPABILITY_MEMBERS, Capabilities, RandomAgent, capabilities, check_agent


def test_the_built_in_agents_declare_what_they_offer_and_have_it() -> None:
    from agent_worker.bc.agent import BcAgent
    from agent_worker.feudalnav.agent import FeudalNavAgent
    from sim_worker.evaluation.baselines import OracleAgent

    assert check_agent(RandomAgent) == Capabilities(observes=False)
    assert check_agent(OracleAgent) == Capabilities(observes=False)
    assert check_agent(BcAgent) == Capabilities(goal_confidence=True, batched=True)
    assert check_agent(FeudalNavAgent) == Capabilities(goal_confidence=True, waypoint=True, landmarks=True,
                                                       interventions=True, episode_info=True, batched=True)


def test_every_flag_names_its_members() -> None:
    flags = {f for f in Capabilities.__dataclass_fields__ if f != "observes"}
    assert set(CAPABILITY_MEMBERS) == flags


@pytest.mark.parametrize("flag", sorted(CAPABILITY_MEMBERS))
def test_a_promised_member_that_is_missing_is_named(flag: str) -> None:
    class Promising(RandomAgent):
        capabilities = Capabilities(**{flag: True})

    with pytest.raises(TypeError, match=rf"Promising lacks .*{CAPABILITY_MEMBERS[flag][0]} \(for {flag}\)"):
        check_agent(Promising())
    with pytest.raises(TypeError, match=r"agent Promising lacks"):  # the class itself, as the registry may hold it
        check_agent(Promising)


def test_an_agent_without_a_declaration_observes_and_offers_nothing_more() -> None:
    class Plain:
        def reset(self, goal, *, seed):  # type: ignore[no-untyped-def]
            pass

        def act(self, observation):  # type: ignore[no-untyped-def]
            return 0

        last_goal_confidence = 0.9  # not declared: never read

    assert check_agent(Plain()) == Capabilities()
    with pytest.raises(TypeError, match="reset, act"):
        check_agent(object())


def test_a_declaration_of_the_wrong_type_is_an_error() -> None:
    class Odd(RandomAgent):
        capabilities = {"observes": False}  # type: ignore[assignment]

    with pytest.raises(TypeError, match="must be a services.agents.Capabilities, got dict"):
        capabilities(Odd())
