"""`feudalnav api`: the REST api and scheduler, with the bus bridge when api/bus_bridge.py provides one.

The bridge module is looked up by name so that the api runs (and its tests pass) without Zenoh. It may define
`add_arguments(parser)` to add its options (e.g. --connect), and must define
`make_bridge(scheduler, settings, args) -> object with start()/stop()`.
"""

from __future__ import annotations

import argparse
import importlib
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

BRIDGE_MODULE = "api.bus_bridge"


def _bridge_module() -> ModuleType | None:
    try:
        return importlib.import_module(BRIDGE_MODULE)
    except ModuleNotFoundError as err:
        if err.name == BRIDGE_MODULE:
            return None
        raise


def register(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    parser = sub.add_parser(
        "api",
        help="run the REST api and scheduler",
        description="Serve the job api (FastAPI under uvicorn); migrations are applied to the database first. "
        "Without FEUDALNAV_API_TOKEN the bearer token is read from (or created in) <data-dir>/api_token.",
    )
    parser.add_argument("--host", help="HTTP listen address (default 127.0.0.1)")
    parser.add_argument("--port", type=int, help="HTTP listen port (default 8000)")
    parser.add_argument("--db-url", help="SQLAlchemy database URL (default: SQLite in the data folder)")
    parser.add_argument("--data-dir", type=Path, help="houses, episodes, database, token")
    parser.add_argument("--listen", action="append", metavar="ENDPOINT", help="Zenoh listen endpoint (repeatable)")
    parser.add_argument("--no-bus", action="store_true", help="REST only: no Zenoh bridge (workers cannot connect)")
    bridge = _bridge_module()
    if bridge is not None and hasattr(bridge, "add_arguments"):
        bridge.add_arguments(parser)
    parser.set_defaults(func=run)


def settings_from_args(args: argparse.Namespace) -> Any:
    from api.settings import ApiSettings

    overrides: dict[str, Any] = {
        name: value
        for name, value in (
            ("host", args.host),
            ("port", args.port),
            ("database_url", args.db_url),
            ("data_dir", args.data_dir),
            ("zenoh_listen", args.listen),
        )
        if value is not None
    }
    return ApiSettings(**overrides)


def run(args: argparse.Namespace) -> int:
    from api.app import serve

    settings = settings_from_args(args)
    bridge = None if args.no_bus else _bridge_module()
    factory: Callable[[Any, Any], Any] | None = None
    if bridge is not None:
        def make_bridge(scheduler: Any, api_settings: Any) -> Any:
            return bridge.make_bridge(scheduler, api_settings, args)

        factory = make_bridge

    print(f"feudalnav api: http://{settings.host}:{settings.port} (token: {settings.api_token_file if settings.api_token is None else 'from settings'})")
    serve(settings, bridge_factory=factory)
    return 0
