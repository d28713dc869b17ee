"""Worker ids bound to Zenoh user names: the router's access control (`access_control`) made from the dictionary.

With user/password authentication alone, every credentialed session may do what any worker does, under any
worker id it names. With `zenoh_bind_worker_ids` the embedded router also gets an access-control section, made
here from the user names of its dictionary, in which everything is denied but what a worker whose id is its user
name U (or U.N, the runner processes of a sim worker U) needs:

- ask the api on its own keys, `feudalnav/api/U/lease|result|failure` (Keys.api_key), and get the replies:
  the api takes the worker id from the key and refuses a message naming another, so a session of user U can
  neither take a lease for another worker nor report or fail one that another worker holds;
- ask any agent worker for steps on its own step keys, `feudalnav/agent/<agent>/step/U` (Keys.agent_step), and serve
  steps only on its own key `feudalnav/agent/U/step/*`: no session can pose as another agent worker and be sent its
  episodes, and an agent worker keeps each episode to the sim worker whose key reset it, so no session can step,
  nudge or end another's episode;
- announce, as an agent worker, the agents it serves only on its own key `feudalnav/agent/U/catalog` (Keys.agent_catalog);
- hold only its own liveliness token (`feudalnav/liveliness/<kind>/U`);
- hear the cancels and interventions of its own leases only (`feudalnav/episode/U/<lease>/*`), and publish live views
  only of its own (`feudalnav/live/U/<lease>`; the api also drops a view from a worker that does not hold the
  lease): no session learns the lease ids of another worker's episodes, and nothing but the api publishes on an
  episode's keys.

A wildcard in a key a session asks on or declares is no match for these rules (Zenoh matches a message against a
rule only when the rule's key expression includes the message's), so it falls to the default: denied.

User names must be valid worker ids (Keys.check_id) and hold no '.', so that one user's ids are never another's.
The api's own session is the router here; an api that connects to an external router needs that router to be
given `access_control(dictionary, api_user=...)` (`feudalnav zenoh-acl`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

ROOT = "feudalnav"  # services.bus.ROOT (bus imports bus_auth, which imports this module)
API_VERBS = ("lease", "result", "failure")  # services.bus.Keys.API_VERBS


def check_user(user: str, where: str) -> str:
    if not user or any(c in user for c in "/*$?#@. ") or len(user) > 120:
        raise ValueError(f"{where}: user {user!r} cannot be bound to worker ids: a user name must be 1-120 characters "
                         "without '/', '*', '$', '?', '#', '@', '.' or spaces (the worker id is the user name, or "
                         "user.N for a sim worker's runner processes)")
    return user


def own_ids(user: str) -> list[str]:
    """Key chunks of the worker ids a user may act as: the name, and name.N."""
    return [user, f"{user}.$*"]


def _rule(rule_id: str, messages: Sequence[str], flows: Sequence[str], keys: Sequence[str]) -> dict[str, Any]:
    return {"id": rule_id, "permission": "allow", "messages": list(messages), "flows": list(flows), "key_exprs": list(keys)}


def access_control(users: Sequence[str], api_user: str | None = None) -> dict[str, Any]:
    """The `access_control` section for a router whose clients are the workers named `users` (and, given
    `api_user`, an api connecting to it, which may do everything on feudalnav/**)."""
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for user in sorted(set(users)):
        check_user(user, "zenoh access control")
        ids = own_ids(user)
        api_keys = [f"{ROOT}/api/{i}/{verb}" for i in ids for verb in API_VERBS]
        steps_out = [f"{ROOT}/agent/*/step/{i}" for i in ids]  # this user's sim workers asking any agent worker
        steps_in = [f"{ROOT}/agent/{i}/step/*" for i in ids]  # this user's agent worker, asked by any sim worker
        episodes = [f"{ROOT}/episode/{i}/*/*" for i in ids]
        catalog = [f"{ROOT}/agent/{i}/catalog" for i in ids]  # this user's agent worker, asked by the api
        mine = [
            _rule(f"{user}:api", ["query"], ["ingress"], api_keys),
            _rule(f"{user}:api-replies", ["reply"], ["egress"], api_keys),
            _rule(f"{user}:steps-out", ["query"], ["ingress"], steps_out),
            _rule(f"{user}:steps-out-replies", ["reply"], ["egress"], steps_out),
            _rule(f"{user}:serve-steps", ["declare_queryable", "reply"], ["ingress"], steps_in),
            _rule(f"{user}:steps-in", ["query"], ["egress"], steps_in),
            _rule(f"{user}:serve-catalog", ["declare_queryable", "reply"], ["ingress"], catalog),
            _rule(f"{user}:catalog-in", ["query"], ["egress"], catalog),
            _rule(f"{user}:token", ["liveliness_token"], ["ingress"], [f"{ROOT}/liveliness/*/{i}" for i in ids]),
            _rule(f"{user}:episodes", ["declare_subscriber"], ["ingress"], episodes),
            _rule(f"{user}:episodes-in", ["put"], ["egress"], episodes),
            _rule(f"{user}:live-views", ["put"], ["ingress"], [f"{ROOT}/live/{i}/*" for i in ids]),
        ]
        rules.extend(mine)
        subjects.append({"id": f"user:{user}", "usernames": [user]})
        policies.append({"id": f"worker:{user}", "rules": [r["id"] for r in mine], "subjects": [f"user:{user}"]})
    if api_user is not None:
        check_user(api_user, "zenoh access control api user")
        everything = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                      "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"]
        rules.append(_rule("api:all", everything, ["ingress", "egress"], [f"{ROOT}/**"]))
        subjects.append({"id": f"api:{api_user}", "usernames": [api_user]})
        policies.append({"id": "api", "rules": ["api:all"], "subjects": [f"api:{api_user}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}
