"""Subcommands of the sim room: houses, maps, episodes, in-process evaluation, demonstrations, goal views,
the sim worker.

Each module of this package is one topic and defines `register(subparsers)`; all of them are registered.
"""

from __future__ import annotations

import argparse
import pkgutil

from services.cli import register_modules


def register(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    register_modules(sub, [f"{__name__}.{m.name}" for m in pkgutil.iter_modules(__path__)])
