"""Subcommands of the agent room: demonstrations import, training, the agent worker."""

from __future__ import annotations

import argparse

from services.cli import register_modules

# Each module defines register(subparsers); split by topic to keep each small.
MODULES = ("agent_worker.cli_train", "agent_worker.cli_goal", "agent_worker.cli_worker")


def register(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    register_modules(sub, MODULES)
