"""The delaying TCP proxy of the latency bench (tests/delay_proxy.py): bytes pass intact and in order, each way
is held the delay asked for, and the delay pipelines (messages sent while earlier ones wait are not held longer)."""

from __future__ import annotations

import os
import socket
import threading
import time
from collections.abc import Iterator

import pytest

from tests.delay_proxy import DelayProxy

DELAY_S = 0.05


@pytest.fixture
def echo_port() -> Iterator[int]:
    """A threaded TCP echo server on 127.0.0.1."""
    server = socket.create_server(("127.0.0.1", 0))
    server.settimeout(0.2)
    stop = threading.Event()

    def echo(conn: socket.socket) -> None:
        with conn:
            while data := conn.recv(65536):
                conn.sendall(data)

    def accept() -> None:
        while not stop.is_set():
            try:
                conn, _ = server.accept()
            except TimeoutError:
                continue
            threading.Thread(target=echo, args=(conn,), daemon=True).start()

    t = threading.Thread(target=accept, daemon=True)
    t.start()
    yield int(server.getsockname()[1])
    stop.set()
    t.join(timeout=2)
    server.close()


def _recv_exactly(sock: socket.socket, n: int) -> bytes:
    out = bytearray()
    while len(out) < n:
        chunk = sock.recv(n - len(out))
        assert chunk, "connection closed early"
        out += chunk
    return bytes(out)


def test_bytes_pass_intact_in_order_and_each_round_trip_takes_twice_the_delay(echo_port: int) -> None:
    payload = os.urandom(3 << 20)  # many chunks, bigger than the proxy's reads and the socket buffers
    with DelayProxy(echo_port, DELAY_S) as proxy, socket.create_connection(("127.0.0.1", proxy.port), timeout=5) as sock:
        t0 = time.perf_counter()
        sock.sendall(b"x")
        assert _recv_exactly(sock, 1) == b"x"
        rtt = time.perf_counter() - t0
        sender = threading.Thread(target=sock.sendall, args=(payload,))
        sender.start()
        echoed = _recv_exactly(sock, len(payload))
        sender.join()
        assert echoed == payload
        assert proxy.stats.upstream_bytes == proxy.stats.downstream_bytes == len(payload) + 1
    assert 2 * DELAY_S <= rtt < 2 * DELAY_S + 0.08, rtt


def test_the_delay_pipelines_messages_sent_while_earlier_ones_wait(echo_port: int) -> None:
    n, gap = 20, 0.005
    with DelayProxy(echo_port, DELAY_S) as proxy, socket.create_connection(("127.0.0.1", proxy.port), timeout=5) as sock:
        t0 = time.perf_counter()
        for i in range(n):
            sock.sendall(i.to_bytes(4, "big"))
            time.sleep(gap)
        got = [int.from_bytes(_recv_exactly(sock, 4), "big") for _ in range(n)]
        wall = time.perf_counter() - t0
    assert got == list(range(n))
    assert wall < n * gap + 2 * DELAY_S + 0.1, wall  # one round trip of delay, not one per message


def test_no_delay_is_a_plain_relay_and_a_closed_client_is_dropped(echo_port: int) -> None:
    with DelayProxy(echo_port, 0.0) as proxy:
        for _ in range(3):
            with socket.create_connection(("127.0.0.1", proxy.port), timeout=5) as sock:
                t0 = time.perf_counter()
                sock.sendall(b"ping")
                assert _recv_exactly(sock, 4) == b"ping"
                assert time.perf_counter() - t0 < 0.05
        assert proxy.stats.connections == 3
    with pytest.raises(ValueError):
        DelayProxy(echo_port, -1.0)
