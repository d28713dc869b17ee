"""Subcommands of the sim room: houses, maps, episodes, in-process evaluation, the sim worker."""

from __future__ import annotations

import argparse

from services.cli import register_modules

# Each module defines register(subparsers); split by topic to keep each small.
MODULES = (
    "sim_worker.cli_houses", "sim_worker.cli_episodes", "sim_worker.cli_eval", "sim_worker.cli_worker", "sim_worker.cli_demos",
    "sim_worker.cli_goal_views",
)


def register(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    register_modules(sub, MODULES)
