"""`feudalnav demo`: the README's main job on the embedded default.

Builds the test houses and the smoke episodes, starts the embedded service (`feudalnav up`: api with its
Zenoh router, one sim worker, one agent worker), submits an evaluation job of the smoke subset (the oracle by
default), prints the Table 1 layout, then does the same for FeudalNav with its default options and the
committed weights (agent_worker/weights) through the same service, and stops the service. Every step is the
same subcommand a user would type, run as a child.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from services.cli import agent_name
from services.service_cli import wait_healthy
from services.settings import CommonSettings
from services.signals import parent_death_preexec


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "services.cli", *args]


def _port_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def run_demo(args: argparse.Namespace) -> int:
    data_dir = (args.data_dir or CommonSettings().data_dir).resolve()
    for name, port in (("--port", args.port), ("--zenoh-port", args.zenoh_port)):
        if not _port_free(port):
            raise ValueError(f"{name} {port} is in use on 127.0.0.1: stop what holds it or pass another {name}")
    print(f"[demo] data folder: {data_dir}", flush=True)
    built = subprocess.run(_cli("episodes", "--split", "test", "--subset", args.subset, "--data-dir", str(data_dir)))
    if built.returncode != 0:
        return built.returncode
    up = subprocess.Popen(
        _cli("up", "--data-dir", str(data_dir), "--port", str(args.port), "--zenoh-port", str(args.zenoh_port)),
        start_new_session=True,  # its own group: the last resort below kills the whole service tree
        preexec_fn=parent_death_preexec(),  # and it stops if the demo is killed
    )
    try:
        url = f"http://127.0.0.1:{args.port}"
        if not wait_healthy(url, args.startup_timeout, up):
            print(f"[demo] the service did not answer at {url} within {args.startup_timeout:g} s", file=sys.stderr)
            return 1

        def submit(agent: str, variant: list[str]) -> int:
            argv = [
                "submit", "--agent", agent, "--split", "test", "--subset", args.subset,
                "--api", url, "--data-dir", str(data_dir), "--wait",
                "--timeout", str(args.timeout),
            ]
            for item in variant:
                argv += ["--variant", item]
            print(f"[demo] {agent} on the test {args.subset} subset, through the service", flush=True)
            t0 = time.monotonic()
            code = subprocess.run(_cli(*argv)).returncode
            print(f"[demo] {agent}: {time.monotonic() - t0:.0f} s", flush=True)
            return code

        code = submit(args.agent, args.variant)
        if code == 0 and args.feudalnav and args.agent != "feudalnav":
            # the learned agent after the privileged one: default options, the committed weights, the NRNS
            # 500-step cap (it rarely stops, so this is the long part of the demo)
            code = submit("feudalnav", [])
        return code
    finally:
        if up.poll() is None:
            # `up` alone: it stops the workers first, then the api
            up.send_signal(signal.SIGTERM)
            try:
                up.wait(timeout=60)
            except subprocess.TimeoutExpired:
                os.killpg(up.pid, signal.SIGKILL)
                up.wait()


def register(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    p = sub.add_parser("demo", help="the main job: build test houses + smoke episodes, run the oracle then FeudalNav through the embedded service, print Table 1 of each")
    p.add_argument("--agent", default="oracle", type=agent_name, help="agent to evaluate (default oracle)")
    p.add_argument("--variant", action="append", default=[], metavar="KEY=VALUE", help="agent variant flag (repeatable)")
    p.add_argument("--subset", default="smoke", help="test subset (default smoke: 2 episodes per cell)")
    p.add_argument("--no-feudalnav", dest="feudalnav", action="store_false",
                   help="stop after the first agent's table (by default FeudalNav follows, with the committed weights)")
    p.add_argument("--data-dir", type=Path, default=None, help="default: FEUDALNAV_DATA_DIR or ./data of the checkout")
    p.add_argument("--port", type=int, default=8000, help="api HTTP port (default 8000)")
    p.add_argument("--zenoh-port", type=int, default=7447, help="embedded Zenoh router port (default 7447)")
    p.add_argument("--timeout", type=float, default=1800.0, help="give up on each job after this many seconds (default 1800)")
    p.add_argument("--startup-timeout", type=float, default=180.0, help="seconds to wait for the service to answer")
    p.set_defaults(func=run_demo)
