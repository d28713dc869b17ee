"""`feudalnav agents`: the agents this installation serves (built-in and plugins), their options, and the
plugins it found but cannot serve, with why."""

from __future__ import annotations

import argparse
import json

from services.agent_registry import ENTRY_POINT_GROUP, registry, spec_json
from services.agents import AgentSpec, Capabilities, capabilities


def _capabilities(spec: AgentSpec) -> Capabilities | None:
    if spec.privileged:
        return None
    try:
        return capabilities(spec.resolve())
    except Exception:  # its factory cannot be imported here: shown without
        return None


def run_agents(args: argparse.Namespace) -> int:
    reg = registry()
    if args.json:
        print(json.dumps({"agents": [spec_json(s, _capabilities(s)) for s in reg.specs.values()], "problems": reg.problems}, indent=2))
        return 0
    for spec in reg.specs.values():
        origin = f"{spec.distribution or 'source tree'} {spec.version or ''}".strip()
        print(f"{spec.name:<16} {origin:<24} {spec.description}")
        for o in spec.options:
            print(f"    {o.name}={o.default!r}: {o.accepts()}. {o.description}")
    for label, why in reg.problems.items():
        print(f"not served: {label}: {why}")
    return 0


def register(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    p = sub.add_parser("agents", help=f"list the agents this installation serves (entry points of {ENTRY_POINT_GROUP!r})")
    p.add_argument("--json", action="store_true", help="print them as JSON (the shape of GET /agents)")
    p.set_defaults(func=run_agents)
