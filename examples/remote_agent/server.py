"""A stand-alone agent worker: serves the DepthWalker policy on the feudalnav bus, importing only eclipse-zenoh
and numpy (not feudalnav). Written from docs/protocol.md.

    python server.py --connect tcp/127.0.0.1:7447 --id remote-0

The api then lists `depth_walker` in GET /agents (served by remote-0) and leases its jobs' episodes here.
"""

from __future__ import annotations

import argparse
import json
import signal
import struct
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parent))
from policy import DepthWalker  # noqa: E402

AGENT = "depth_walker"
VERSION = "1.0"
OPTIONS = [
    {"name": "stop_probability", "type": "number", "default": 0.02, "description": "chance of stopping at each step",
     "minimum": 0.0, "maximum": 1.0},
    {"name": "clearance_m", "type": "number", "default": 0.6, "description": "turn when the way ahead is closer (m)",
     "minimum": 0.0, "exclusive_minimum": True},
]
PREFIX = struct.Struct("<4sHI")
IDLE_S = 300.0


class BadMessage(ValueError):
    pass


def encode(header: dict[str, Any], version: int = 2) -> bytes:
    head = json.dumps(header, separators=(",", ":")).encode()
    return PREFIX.pack(b"FNAV", version, len(head)) + head


def decode(data: bytes) -> tuple[dict[str, Any], np.ndarray | None, np.ndarray | None]:
    """(header, rgb, depth) of a step request; rgb / depth None when it carries no observation."""
    if len(data) < PREFIX.size:
        raise BadMessage("payload too short")
    magic, version, n = PREFIX.unpack_from(data)
    if magic != b"FNAV" or version not in (2, 3, 4) or PREFIX.size + n > len(data):
        raise BadMessage(f"not a feudalnav message (magic {magic!r}, version {version})")
    header = json.loads(data[PREFIX.size : PREFIX.size + n])
    if not isinstance(header, dict) or header.get("type") != "step_request":
        raise BadMessage("expected a step_request")
    body = memoryview(data)[PREFIX.size + n :]
    obs = header.pop("obs", None)
    if obs is None:
        if len(body):
            raise BadMessage("unexpected body")
        return header, None, None
    h, w = int(obs["h"]), int(obs["w"])
    if obs.get("rgb") != "u1" or obs.get("depth") != "<f4" or len(body) != h * w * 7:
        raise BadMessage("observation body does not match its header")
    rgb = np.frombuffer(body, np.uint8, h * w * 3).reshape(h, w, 3)
    depth = np.frombuffer(body, "<f4", h * w, h * w * 3).reshape(h, w)
    return header, rgb, depth


@dataclass
class Episode:
    policy: DepthWalker
    caller: str
    last_index: int = -1
    last_reply: bytes = b""
    interventions: set[str] = field(default_factory=set)
    seen: float = field(default_factory=time.monotonic)


class Server:
    def __init__(self, worker_id: str) -> None:
        self.worker_id = worker_id
        self.episodes: dict[str, Episode] = {}
        self.lock = threading.Lock()

    def reply(self, req: dict[str, Any], action: int | None = None, error: str | None = None, uses: bool | None = None) -> bytes:
        return encode({"type": "step_reply", "lease_id": req["lease_id"], "step_index": req["step_index"], "action": action,
                       "error": error, "uses_observations": uses})

    def handle(self, caller: str, data: bytes) -> bytes:
        req, _rgb, depth = decode(data)
        op, lease = req.get("op"), req.get("lease_id")
        now = time.monotonic()
        for gone in [k for k, e in self.episodes.items() if now - e.seen > IDLE_S]:
            del self.episodes[gone]
        ep = self.episodes.get(lease)
        if ep is not None and ep.caller != caller and op != "describe":
            return self.reply(req, error=f"episode {lease} belongs to sim worker {ep.caller}")
        if op == "describe":
            return self.reply(req, uses=True) if req.get("agent_name") == AGENT else self.reply(req, error=f"no agent {req.get('agent_name')!r} here")
        if op == "end":
            self.episodes.pop(lease, None)
            return self.reply(req)
        if op == "reset":
            if ep is not None and ep.last_index == -1 and ep.last_reply:
                return ep.last_reply
            if req.get("agent_name") != AGENT:
                return self.reply(req, error=f"this agent worker serves only {AGENT}")
            try:
                policy = DepthWalker(**req.get("agent_options", {}))
            except TypeError as err:
                return self.reply(req, error=f"bad options: {err}")
            policy.reset(int(req.get("seed", 0)))
            out = self.reply(req, uses=True)
            self.episodes[lease] = Episode(policy, caller, -1, out)
            return out
        if ep is None:
            return self.reply(req, error=f"unknown episode {lease!r}")
        ep.seen = now
        if op == "intervention":
            ep.interventions.add(str((req.get("intervention") or {}).get("intervention_id", "")))
            return self.reply(req)  # this agent has no landmark graph: nothing to apply
        index = int(req["step_index"])
        if index == ep.last_index:
            return ep.last_reply
        if index != ep.last_index + 1 or depth is None:
            return self.reply(req, error=f"step {index} out of order or without an observation (last {ep.last_index})")
        out = self.reply(req, action=ep.policy.act(depth))
        ep.last_index, ep.last_reply = index, out
        return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--connect", default="tcp/127.0.0.1:7447")
    parser.add_argument("--id", default="remote-0")
    args = parser.parse_args()
    server = Server(args.id)
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([args.connect]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    catalog = encode({"type": "agent_catalog", "agent_worker_id": args.id,
                      "agents": [{"name": AGENT, "version": VERSION, "description": DepthWalker.__doc__, "options": OPTIONS}]}, 4)

    def on_step(query: Any) -> None:
        parts = str(query.key_expr).split("/")
        if len(parts) != 5 or "*" in parts[4]:
            query.reply_err(f"ask on feudalnav/agent/{args.id}/step/<sim worker id>")
            return
        try:
            with server.lock:
                out = server.handle(parts[4], query.payload.to_bytes() if query.payload is not None else b"")
        except (BadMessage, ValueError, KeyError) as err:
            query.reply_err(f"malformed step request: {err}")
            return
        query.reply(query.key_expr, out)

    with zenoh.open(conf) as session:
        steps = session.declare_queryable(f"feudalnav/agent/{args.id}/step/*", on_step)
        cat = session.declare_queryable(f"feudalnav/agent/{args.id}/catalog", lambda q: q.reply(q.key_expr, catalog))
        token = session.liveliness().declare_token(f"feudalnav/liveliness/agent/{args.id}")
        print(f"remote agent worker {args.id} serving {AGENT} via {args.connect}", flush=True)
        while not stop.wait(0.5):
            pass
        token.undeclare()
        cat.undeclare()
        steps.undeclare()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
