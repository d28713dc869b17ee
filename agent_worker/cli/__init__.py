"""Subcommands of the agent room: training, the goal matcher's training, the agent worker.

Each module of this package is one topic and defines `register(subparsers)`; all of them are registered.
"""

from __future__ import annotations

import argparse
import pkgutil

from services.cli import register_modules


def register(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    register_modules(sub, [f"{__name__}.{m.name}" for m in pkgutil.iter_modules(__path__)])
