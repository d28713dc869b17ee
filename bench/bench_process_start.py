"""What a service process of the tests costs to start: forked from the tests' zygote (tests/zygote.py) against a
plain `python -m services.cli` by Popen, and an httpx client with and without a shared SSL context.

Rounds interleave the two ways (this VM's speed drifts within minutes). Per way: the api's time from the start
request to its first 200 on /health, and the time from SIGTERM to its exit; an agent worker's and a sim worker's
time until the api lists them alive. Records bench/results/process_start.json.

    python bench/bench_process_start.py [--rounds 5]
"""

from __future__ import annotations

import argparse
import os
import signal
import ssl
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import httpx  # noqa: E402

from benchlib import machine_info, record  # noqa: E402
from tests import zygote  # noqa: E402
from tests.test_service_support import Service, clean_env, make_data, tls  # noqa: E402


def one_round(data: Path, logs: Path, forked: bool) -> dict[str, float]:
    os.environ["FEUDALNAV_TEST_ZYGOTE"] = "1" if forked else "0"
    svc = Service(data_dir=data, log_dir=logs)
    try:
        t0 = time.perf_counter()
        svc.start_api()
        api_up = time.perf_counter() - t0
        t0 = time.perf_counter()
        svc.start_agent()
        svc.start_sim("sim-0", 1)
        with svc.client() as c:
            while {w["kind"] for w in c.get("/workers").json() if w["alive"]} < {"sim", "agent"}:
                time.sleep(0.05)
        workers_up = time.perf_counter() - t0
        api = svc.procs["api"]
        for name in ("sim-0", "agent-0"):
            svc.procs[name].stop()
        t0 = time.perf_counter()
        api.signal(signal.SIGTERM)
        api.proc.wait(timeout=30)  # type: ignore[union-attr]
        api_stop = time.perf_counter() - t0
        return {"api_up_s": api_up, "workers_up_s": workers_up, "api_stop_s": api_stop}
    finally:
        svc.stop()
        os.environ.pop("FEUDALNAV_TEST_ZYGOTE", None)


def client_cost(n: int = 40) -> dict[str, float]:
    out = {}
    for name, kw in (("new_ssl_context", {}), ("shared_ssl_context", {"verify": tls()})):
        t0 = time.process_time()
        for _ in range(n):
            with httpx.Client(timeout=30.0, **kw):  # type: ignore[arg-type]
                pass
        out[f"httpx_client_cpu_ms_{name}"] = (time.process_time() - t0) / n * 1000
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-start-"))
    make_data(tmp / "data", houses=1, per_cell=1)
    t0 = time.perf_counter()
    zygote.shared(clean_env())
    zygote_start = time.perf_counter() - t0
    rows: dict[str, list[dict[str, float]]] = {"forked": [], "plain": []}
    for r in range(args.rounds):
        for way in (("forked", "plain") if r % 2 == 0 else ("plain", "forked")):
            rows[way].append(one_round(tmp / "data", tmp, way == "forked"))
            print(way, {k: round(v, 2) for k, v in rows[way][-1].items()}, flush=True)
    medians: dict[str, Any] = {way: {k: statistics.median(x[k] for x in rs) for k in rs[0]} for way, rs in rows.items()}
    payload = {"machine": machine_info(("httpx",)), "rounds": args.rounds, "zygote_start_s": zygote_start,
               "median": medians, "raw": rows, **client_cost(),
               "api_up_plain_over_forked": medians["plain"]["api_up_s"] / medians["forked"]["api_up_s"],
               "ssl_context_cpu_ms": _ssl_cost()}
    print({k: (round(v, 3) if isinstance(v, float) else v) for k, v in payload.items() if k not in ("raw", "machine")})
    print("recorded", record("process_start", payload))


def _ssl_cost(n: int = 40) -> float:
    t0 = time.process_time()
    for _ in range(n):
        ssl.create_default_context()
    return (time.process_time() - t0) / n * 1000


if __name__ == "__main__":
    main()
