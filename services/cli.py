"""The `feudalnav` console command.

Each room contributes its subcommands through a `cli` module with `register(subparsers)`; rooms are
found by name so that this room imports none of them, and a subcommand imports its heavy dependencies
(pybullet, torch) only when it runs.
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import os
import sys
from collections.abc import Callable, Sequence
from typing import Any

from services.signals import freeze_heap_for_exit

ROOM_CLIS = ("sim_worker.cli", "agent_worker.cli", "api.cli", "api.users_cli", "services.service_cli", "services.demo_cli", "services.agents_cli")


def parse_key_values(items: Sequence[str], flag: str) -> dict[str, Any]:
    """`KEY=VALUE` options (agent variant flags): values are JSON when they parse as JSON, else strings."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"{flag} {item!r}: expected KEY=VALUE")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity), not the machine's count."""
    return max(1, len(os.sched_getaffinity(0))) if hasattr(os, "sched_getaffinity") else max(1, os.cpu_count() or 1)


def count_or_auto(flag: str) -> Callable[[str], str]:
    """An argparse type for `flag`: 'auto' or a positive integer, kept as the text (the caller resolves auto)."""
    def parse(value: str) -> str:
        if value == "auto":
            return value
        try:
            n = int(value)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{flag} must be a positive integer or 'auto', got {value!r}") from None
        if n < 1:
            raise argparse.ArgumentTypeError(f"{flag} must be >= 1, got {n}")
        return str(n)

    return parse


def processes_or_auto(flag: str) -> Callable[[str], int]:
    """An argparse type for `flag`: a number of processes, 'auto' being one per usable core."""
    text = count_or_auto(flag)
    return lambda value: usable_cores() if text(value) == "auto" else int(value)


def agent_name(value: str) -> str:
    """An argparse type: the name of a registered agent (services.agent_registry), or the registry's reason why not."""
    from services.agent_registry import agent_spec

    try:
        return agent_spec(value).name
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def register_modules(sub: "argparse._SubParsersAction[argparse.ArgumentParser]", names: Sequence[str]) -> None:
    """Let each named module add its subcommands; a module that does not exist yet is skipped."""
    for name in names:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as err:
            if err.name == name:
                continue
            raise
        module.register(sub)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="feudalnav",
        description="Evaluate FeudalNav image-goal navigation agents in procedurally built pybullet houses.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    register_modules(sub, ROOM_CLIS)
    add_bus_auth_arguments(sub)
    return parser


# The subcommands that open a Zenoh session, and whether they embed the router (services/bus_auth.py).
BUS_COMMANDS = {"api": True, "sim-worker": False, "agent-worker": False}


def add_bus_auth_arguments(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    """The same authentication flags on every bus subcommand, whichever room defines it; `main` exports them
    to the environment, which the settings of every process kind (and the runners they spawn) read."""
    from services.bus_auth import add_cli_arguments

    for name, router in BUS_COMMANDS.items():
        if name in sub.choices:
            add_cli_arguments(sub.choices[name], router=router)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    if not args.verbose:  # the HTTP client logs every request at INFO (a line a poll of `submit --wait`): -v shows them
        for name in ("httpx", "httpcore"):
            logging.getLogger(name).setLevel(logging.WARNING)
    try:
        if args.command in BUS_COMMANDS:
            from services.bus_auth import export_cli_arguments

            export_cli_arguments(args)
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError) as err:
        print(f"feudalnav {args.command}: error: {err}", file=sys.stderr)
        return 2


def run() -> int:
    """The `feudalnav` command (its console script, `python -m services.cli`): main(), then a quick exit
    (services.signals.freeze_heap_for_exit). Not in main(), which tests and scripts call in-process."""
    code = main()
    freeze_heap_for_exit()
    return code


if __name__ == "__main__":
    raise SystemExit(run())
