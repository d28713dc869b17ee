"""A delaying TCP proxy: a network link of fixed latency for tests and benches, where `tc netem` is missing.

`DelayProxy(upstream_port, delay_s)` listens on 127.0.0.1 and forwards every accepted connection to the upstream
(a Zenoh router), holding each chunk of bytes `delay_s` in each direction before it writes it on, in the order it
was read: a worker that connects to `proxy.endpoint` instead of the router sees a round trip of 2 x `delay_s` more,
and its traffic is otherwise untouched. The delay is a pipe's, not a stop-and-wait: chunks read while earlier
ones wait are queued behind them, so bandwidth is not limited by it. Used by bench/bench_latency.py; run alone:
`python -m tests.delay_proxy --upstream 7447 --delay-ms 10 [--port 7448]`.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import threading
from dataclasses import dataclass

CHUNK = 1 << 16


@dataclass
class LinkStats:
    """Bytes forwarded in each direction, over every connection so far."""

    upstream_bytes: int = 0
    downstream_bytes: int = 0
    connections: int = 0


async def _pipe(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, delay_s: float, stats: LinkStats, up: bool) -> None:
    """Copy reader -> writer, each chunk written `delay_s` after it was read, in order; EOF is passed on as well."""
    loop = asyncio.get_running_loop()
    queue: asyncio.Queue[tuple[float, bytes]] = asyncio.Queue()

    async def receive() -> None:
        while True:
            try:
                data = await reader.read(CHUNK)
            except (ConnectionError, OSError):
                data = b""
            queue.put_nowait((loop.time() + delay_s, data))
            if not data:
                return

    async def send() -> None:
        while True:
            due, data = await queue.get()
            wait = due - loop.time()
            if wait > 0:
                await asyncio.sleep(wait)
            if not data:
                with contextlib.suppress(OSError, RuntimeError):
                    if writer.can_write_eof():
                        writer.write_eof()
                return
            # counted before the write: the peer may read the bytes (and a test the counts) before write() returns
            if up:
                stats.upstream_bytes += len(data)
            else:
                stats.downstream_bytes += len(data)
            writer.write(data)
            await writer.drain()

    receiving = asyncio.ensure_future(receive())
    try:
        await send()
    finally:
        receiving.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await receiving


class DelayProxy:
    """A TCP proxy from 127.0.0.1:`port` (0: any free one) to `upstream_host`:`upstream_port`, `delay_s` each way.

    `start()` runs it on an event loop of its own in a daemon thread and returns once it listens; `close()` stops it
    and drops its connections. Also a context manager."""

    def __init__(self, upstream_port: int, delay_s: float, *, upstream_host: str = "127.0.0.1", port: int = 0) -> None:
        if delay_s < 0:
            raise ValueError(f"delay must be >= 0 s, got {delay_s}")
        self.upstream = (upstream_host, upstream_port)
        self.delay_s = delay_s
        self.port = port
        self.stats = LinkStats()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._server: asyncio.base_events.Server | None = None
        self._tasks: set[asyncio.Task[None]] = set()

    @property
    def endpoint(self) -> str:
        """The Zenoh endpoint a client dials to go through the proxy."""
        return f"tcp/127.0.0.1:{self.port}"

    async def _handle(self, client_r: asyncio.StreamReader, client_w: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        assert task is not None
        self._tasks.add(task)
        writers = [client_w]
        try:
            up_r, up_w = await asyncio.open_connection(*self.upstream)
            writers.append(up_w)
            self.stats.connections += 1
            await asyncio.gather(_pipe(client_r, up_w, self.delay_s, self.stats, True),
                                 _pipe(up_r, client_w, self.delay_s, self.stats, False))
        except (ConnectionError, OSError):
            pass
        finally:
            for w in writers:
                w.close()
            self._tasks.discard(task)

    async def serve(self) -> None:
        """Listen on the event loop running now (for callers with a loop of their own)."""
        self._server = await asyncio.start_server(self._handle, "127.0.0.1", self.port)
        self.port = int(self._server.sockets[0].getsockname()[1])

    def start(self) -> DelayProxy:
        ready = threading.Event()
        self._loop = asyncio.new_event_loop()

        def run() -> None:
            assert self._loop is not None
            asyncio.set_event_loop(self._loop)
            self._loop.run_until_complete(self.serve())
            ready.set()
            self._loop.run_forever()

        self._thread = threading.Thread(target=run, name=f"delay-proxy-{self.upstream[1]}", daemon=True)
        self._thread.start()
        if not ready.wait(10):
            raise RuntimeError("delay proxy did not start")
        return self

    def close(self) -> None:
        loop = self._loop
        if loop is None:
            return

        async def shutdown() -> None:
            if self._server is not None:
                self._server.close()
            tasks = list(self._tasks)
            for t in tasks:
                t.cancel()
            await asyncio.wait_for(asyncio.gather(*tasks, return_exceptions=True), timeout=5)

        asyncio.run_coroutine_threadsafe(shutdown(), loop).result(timeout=10)
        loop.call_soon_threadsafe(loop.stop)
        if self._thread is not None:
            self._thread.join(timeout=10)
        loop.close()
        self._loop = None

    def __enter__(self) -> DelayProxy:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--upstream", type=int, required=True, help="upstream port on 127.0.0.1 (the router's)")
    ap.add_argument("--delay-ms", type=float, default=10.0, help="delay each way (default 10 ms: 20 ms round trip)")
    ap.add_argument("--port", type=int, default=0, help="port to listen on (default: a free one)")
    args = ap.parse_args()
    proxy = DelayProxy(args.upstream, args.delay_ms / 1000.0, port=args.port)
    loop = asyncio.new_event_loop()
    loop.run_until_complete(proxy.serve())
    print(f"delay proxy {proxy.endpoint} -> tcp/127.0.0.1:{args.upstream}, {args.delay_ms:g} ms each way", flush=True)
    try:
        loop.run_forever()
    except KeyboardInterrupt:
        pass
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
