"""The four agents this project ships, as the AgentSpecs its pyproject.toml registers in the entry-point group
`feudalnav.agents` (the same way a plugin registers its own, services.agent_registry).

Their factories are named as strings: FeudalNav's and BC's import torch and the oracle's pybullet, which the
api (it reads their options to check a job) must never import.
"""

from __future__ import annotations

from services.agent_options import BC_OPTIONS, FEUDALNAV_OPTIONS, ORACLE_OPTIONS, RANDOM_OPTIONS
from services.agents import AgentSpec

RANDOM = AgentSpec("random", "services.agents:RandomAgent", False, "uniform over forward/left/right, stops at random",
                   RANDOM_OPTIONS)
ORACLE = AgentSpec("oracle", "sim_worker.evaluation.baselines:OracleAgent", True, "shortest-path follower, stops at the goal",
                   ORACLE_OPTIONS)
FEUDALNAV = AgentSpec("feudalnav", "agent_worker.feudalnav.agent:make_agent", False, "FeudalNav (paper), variant flags apply",
                      FEUDALNAV_OPTIONS, digest="agent_worker.nn.checkpoints:feudalnav_digest")
BC = AgentSpec("bc", "agent_worker.bc.agent:make_agent", False,
               "behaviour cloning (paper's BC w/ ResNet + GRU), trained by feudalnav train on the same demonstrations",
               BC_OPTIONS, digest="agent_worker.nn.checkpoints:bc_digest")

BUILTIN_AGENTS: dict[str, AgentSpec] = {spec.name: spec for spec in (RANDOM, ORACLE, FEUDALNAV, BC)}
