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
import sys
from collections.abc import Sequence
from typing import Any

ROOM_CLIS = ("sim_worker.cli", "agent_worker.cli", "api.cli", "services.service_cli", "services.demo_cli", "services.agents_cli")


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


if __name__ == "__main__":
    raise SystemExit(main())
