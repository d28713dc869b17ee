"""`feudalnav users add|list|revoke|rotate`: the users of one service and their tokens, on its database directly
(run where the api's data folder or database is; the api sees each change at its next request).

A new token goes to standard output alone, shown this once (only its salted hash is stored); what is said about it
goes to standard error, so that `TOKEN=$(feudalnav users add alice)` keeps just the token.
"""

from __future__ import annotations

import argparse
import getpass
import json
import sys
from pathlib import Path
from typing import Any

from services.states import ROLES, Role


def register(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    parser = sub.add_parser("users", help="add, list, revoke or rotate the api's users and their tokens",
                            description="Users of one service: each has a token and a role (admin: everything; "
                            "submitter: submit, cancel and steer its own jobs; viewer: read). The api token of "
                            "before users (<data-dir>/api_token or FEUDALNAV_API_TOKEN) is the user 'admin'.")
    verbs = parser.add_subparsers(dest="verb", metavar="VERB", required=True)

    def verb(name: str, help: str) -> argparse.ArgumentParser:
        p = verbs.add_parser(name, help=help, description=help)
        p.add_argument("--data-dir", type=Path, help="the api's data folder (its database and token file)")
        p.add_argument("--db-url", help="SQLAlchemy database URL (default: SQLite in the data folder)")
        p.set_defaults(func=run)
        return p

    add = verb("add", "add a user; its token is printed once")
    add.add_argument("name")
    add.add_argument("--role", choices=ROLES, default=Role.SUBMITTER.value, help="default: submitter")
    verb("list", "list the users (never their tokens)").add_argument("--json", action="store_true", help="JSON lines")
    verb("revoke", "the user's token stops working; its jobs and results stay").add_argument("name")
    verb("rotate", "a new token for the user, printed once; the old one stops working").add_argument("name")


def run(args: argparse.Namespace) -> int:
    from api.settings import ApiSettings
    from api.users import UserError
    from services.db import make_engine, session_factory, upgrade_to_head

    overrides: dict[str, Any] = {k: v for k, v in (("data_dir", args.data_dir), ("database_url", args.db_url)) if v is not None}
    settings = ApiSettings(**overrides)
    engine = make_engine(settings.resolved_database_url)
    try:
        upgrade_to_head(engine)
        sessions = session_factory(engine)
        actor = f"local:{getpass.getuser()}"
        try:
            return _VERBS[args.verb](args, settings, sessions, actor)
        except UserError as err:
            print(f"feudalnav users {args.verb}: error: {err}", file=sys.stderr)
            return 2
    finally:
        engine.dispose()


def _add(args: argparse.Namespace, settings: Any, sessions: Any, actor: str) -> int:
    from api.users import add_user

    token = add_user(sessions, args.name, args.role, actor)
    print(f"user {args.name} ({args.role}) added; its token, shown this once (only its hash is stored):", file=sys.stderr)
    print(token)
    return 0


def _list(args: argparse.Namespace, settings: Any, sessions: Any, actor: str) -> int:
    from api.users import list_users

    users = list_users(sessions)
    if args.json:
        for u in users:
            print(json.dumps({"name": u.name, "role": u.role, "active": u.active, "api_token": u.legacy,
                              "created_at": u.created_at.isoformat(), "rotated_at": u.rotated_at and u.rotated_at.isoformat(),
                              "revoked_at": u.revoked_at and u.revoked_at.isoformat()}))
        return 0
    if not users:
        print("no users yet: the api token's user, admin, is added when the api first starts", file=sys.stderr)
    for u in users:
        state = f"revoked {u.revoked_at:%Y-%m-%d %H:%M}" if u.revoked_at else "active"
        note = "  (the api token)" if u.legacy else ""
        print(f"{u.name:24s} {u.role:10s} {state:22s} since {u.created_at:%Y-%m-%d %H:%M}{note}")
    return 0


def _revoke(args: argparse.Namespace, settings: Any, sessions: Any, actor: str) -> int:
    from api.users import revoke_user

    revoke_user(sessions, args.name, actor)
    print(f"user {args.name} revoked: its token is refused from the api's next request on", file=sys.stderr)
    return 0


def _rotate(args: argparse.Namespace, settings: Any, sessions: Any, actor: str) -> int:
    from api.settings import write_token_file
    from api.users import rotate_user

    token, was_api_token = rotate_user(sessions, args.name, actor)
    print(f"user {args.name}: new token, shown this once; the old one is refused from now on:", file=sys.stderr)
    print(token)
    if was_api_token:
        if settings.api_token is None and settings.api_token_file.is_file():
            write_token_file(settings.api_token_file, token)
            print(f"(written into {settings.api_token_file} as well, for the clients that read it)", file=sys.stderr)
        else:
            print("(FEUDALNAV_API_TOKEN still holds the old one: set it to the new token)", file=sys.stderr)
    return 0


_VERBS = {"add": _add, "list": _list, "revoke": _revoke, "rotate": _rotate}
