"""`feudalnav sim-worker`: pull episodes from the api over the Zenoh bus and run them."""

from __future__ import annotations

import argparse
from pathlib import Path

from services.cli import processes_or_auto
from services.signals import stop_on_signals


def register(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    p = sub.add_parser("sim-worker", help="run episodes leased by the api, over Zenoh")
    p.add_argument("--connect", action="append", metavar="ENDPOINT", help="router endpoint, e.g. tcp/HOST:7447 (repeatable)")
    p.add_argument("--id", dest="worker_id", help="worker id (default sim-HOST-PID)")
    p.add_argument("--concurrency", "-k", type=int, help="episodes run at once per runner process (default 2)")
    p.add_argument("--max-concurrency", type=int, help="up to this many episodes per runner process while they wait on a far agent worker and the host has idle CPU (default: --concurrency)")
    p.add_argument("--processes", "-p", type=processes_or_auto("--processes"), help="runner processes, or 'auto' for one per usable core (default 1)")
    p.add_argument("--width", type=int, help="camera width (default 120, sim_worker.world.render.DEFAULT_RESOLUTION)")
    p.add_argument("--height", type=int, help="camera height (default 90)")
    p.add_argument("--renderer", choices=("tiny", "egl"), help="pybullet renderer (default tiny)")
    p.add_argument("--houses", type=Path, dest="houses_path", help="houses folder (default DATA_DIR/houses)")
    p.add_argument("--data-dir", type=Path, help="data folder")
    p.add_argument("--step-timeout", type=float, dest="step_timeout_s", help="seconds to wait for an agent reply")
    p.add_argument("--no-shm", action="store_true", help="do not use Zenoh shared memory")
    p.add_argument("--nice", type=int, help="lower the runner processes' CPU priority by N (0-19), so that an agent worker on the same machine keeps its core")
    p.add_argument("--always-render", action="store_true", help="send images even to agents that ignore them (benchmarks)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from sim_worker.service.worker import SimWorkerSettings, main

    keys = ("connect", "worker_id", "concurrency", "max_concurrency", "processes", "width", "height", "renderer", "houses_path", "data_dir", "step_timeout_s", "nice")
    overrides = {k: getattr(args, k) for k in keys if getattr(args, k) is not None}
    if args.no_shm:
        overrides["shared_memory"] = False
    if args.always_render:
        overrides["always_render"] = True
    settings = SimWorkerSettings(**overrides)
    return main(settings, stop_on_signals())  # the first SIGTERM/SIGINT stops it; later ones cannot deadlock it
