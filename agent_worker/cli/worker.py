"""`feudalnav agent-worker`: serve agents to sim workers over the Zenoh bus."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from services.agent_options import INFERENCE_BACKENDS
from services.signals import stop_on_signals


def register(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    p = sub.add_parser("agent-worker", help="serve agent steps to sim workers over Zenoh")
    p.add_argument("--connect", action="append", metavar="ENDPOINT", help="router endpoint, e.g. tcp/HOST:7447 (repeatable)")
    p.add_argument("--id", dest="worker_id", help="worker id (default agent-HOST-PID)")
    p.add_argument("--max-episodes", type=int, help="episodes served at once (default 64)")
    p.add_argument("--batch-window-ms", type=float, help="how long to wait for more steps to batch (default 2)")
    p.add_argument("--max-batch", type=int, help="requests handled together (default 0 = half the batchable episodes, rounded up)")
    p.add_argument("--idle-timeout", type=float, dest="idle_timeout_s", help="forget an idle episode after SECONDS")
    p.add_argument("--no-shm", action="store_true", help="do not use Zenoh shared memory")
    p.add_argument("--agents", help="comma-separated agents to serve (default: every non-privileged agent installed here; "
                   "`feudalnav agents` lists them); the worker announces them to the api")
    p.add_argument("--torch-threads", type=int, default=0,
                   help="torch CPU threads (default 0 = torch's own: every core). Beside other busy processes use "
                        "fewer: OpenMP threads spin while they wait, and oversubscribed cores slow every step")
    p.add_argument("--backend", choices=INFERENCE_BACKENDS,
                   help="where the agents' networks run, for jobs whose options name no backend (default: each agent's "
                        "own, onnx); onnx and onnx-int8 export the weights once into DATA_DIR/cache/onnx")
    p.add_argument("--data-dir", type=Path, help="data folder whose cache/onnx holds the exported networks "
                   "(default: FEUDALNAV_DATA_DIR or ./data)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from agent_worker.serve.worker import AgentWorkerSettings, main

    if args.data_dir is not None:
        os.environ["FEUDALNAV_DATA_DIR"] = str(args.data_dir)  # the export cache (agent_worker/nn/backends.py)

    if args.torch_threads < 0:
        raise ValueError(f"--torch-threads must be >= 0, got {args.torch_threads}")
    if args.torch_threads:
        import torch

        torch.set_num_threads(args.torch_threads)

    overrides = {k: getattr(args, k) for k in ("connect", "worker_id", "max_episodes", "batch_window_ms", "max_batch", "idle_timeout_s",
                                               "backend") if getattr(args, k) is not None}
    if args.no_shm:
        overrides["shared_memory"] = False
    if args.agents is not None:
        overrides["agents"] = [a.strip() for a in args.agents.split(",") if a.strip()]
    settings = AgentWorkerSettings(**overrides)
    return main(settings, stop_on_signals())  # the first SIGTERM/SIGINT stops it; later ones cannot deadlock it
