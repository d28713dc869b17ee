"""The REST load bench's poller (bench/lean_http.py): it reads whole answers (Content-Length and chunked) over one
keep-alive connection, reconnects once when the server closed an idle connection, and names what it cannot read.
Against the real api too: the same status, headers and body as httpx."""

from __future__ import annotations

import asyncio
import sys
from collections.abc import Awaitable, Callable
from pathlib import Path

import httpx
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

from lean_http import HTTPClientError, LeanClient  # noqa: E402

Handler = Callable[[asyncio.StreamReader, asyncio.StreamWriter], Awaitable[None]]


async def serve(handler: Handler) -> tuple[asyncio.Server, str]:
    server = await asyncio.start_server(handler, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    return server, f"http://127.0.0.1:{port}"


async def read_request(reader: asyncio.StreamReader) -> bytes:
    return await reader.readuntil(b"\r\n\r\n")


def answer_once(raw: bytes, served: list[int] | None = None) -> Handler:
    """A server side that reads one request, writes `raw` and closes the connection without saying so."""

    async def handler(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        await read_request(reader)
        if served is not None:
            served.append(1)
        writer.write(raw)
        await writer.drain()
        writer.close()

    return handler


def test_content_length_and_keep_alive() -> None:
    connections: list[int] = []
    requests: list[bytes] = []

    async def handler(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        connections.append(1)
        while True:
            try:
                head = await read_request(reader)
            except asyncio.IncompleteReadError:
                break
            requests.append(head)
            body = head.split(b" ")[1] * 3
            writer.write(b"HTTP/1.1 200 OK\r\nContent-Type: text/plain\r\nX-Read-Cache: hit\r\n"
                         b"Content-Length: " + str(len(body)).encode() + b"\r\n\r\n" + body)
            await writer.drain()
        writer.close()

    async def go() -> None:
        server, url = await serve(handler)
        async with server:
            c = LeanClient(url)
            for path in ("/a", "/jobs/1?limit=5"):
                r = await c.get(path, headers={"If-None-Match": '"x"'})
                assert (r.status_code, r.body, r.headers["x-read-cache"]) == (200, path.encode() * 3, "hit")
            await c.aclose()
        assert len(connections) == 1, "two GETs should share one connection"
        assert requests[1].startswith(b"GET /jobs/1?limit=5 HTTP/1.1\r\nHost: 127.0.0.1:")
        assert b'If-None-Match: "x"' in requests[0]

    asyncio.run(go())


def test_chunked_body() -> None:
    async def go() -> None:
        server, url = await serve(answer_once(b"HTTP/1.1 200 OK\r\nTransfer-Encoding: chunked\r\n\r\n"
                                              b"5\r\nhello\r\n7;ext=1\r\n, world\r\n0\r\nX-Trailer: t\r\n\r\n"))
        async with server:
            r = await LeanClient(url).get("/")
        assert r.body == b"hello, world"

    asyncio.run(go())


def test_reconnects_once_after_the_server_closed_an_idle_connection() -> None:
    served: list[int] = []

    async def go() -> None:  # one answer per connection
        server, url = await serve(answer_once(b"HTTP/1.1 204 No Content\r\nContent-Length: 0\r\n\r\n", served))
        async with server:
            c = LeanClient(url)
            assert (await c.get("/1")).status_code == 204
            await asyncio.sleep(0.05)
            assert (await c.get("/2")).status_code == 204
            await c.aclose()
        assert len(served) == 2

    asyncio.run(go())


def test_what_it_cannot_read_is_named() -> None:
    async def go() -> None:
        server, url = await serve(answer_once(b"SSH-2.0-OpenSSH\r\n\r\n"))
        async with server:
            with pytest.raises(HTTPClientError, match="not an HTTP/1.1 status line: b'SSH-2.0"):
                await LeanClient(url).get("/")

    asyncio.run(go())
    with pytest.raises(ValueError, match="plain http"):
        LeanClient("https://example.org")


def test_same_answers_as_httpx_from_the_api(tmp_path: Path) -> None:
    import uvicorn

    from api.app import create_app
    from api.settings import ApiSettings

    app = create_app(ApiSettings(data_dir=tmp_path, api_token="t" * 20, database_url=f"sqlite:///{tmp_path / 'db.sqlite'}"))

    async def go() -> None:
        config = uvicorn.Config(app, host="127.0.0.1", port=0, log_level="warning", lifespan="on")
        server = uvicorn.Server(config)
        task = asyncio.ensure_future(server.serve())
        while not server.started:
            await asyncio.sleep(0.01)
        port = server.servers[0].sockets[0].getsockname()[1]
        url = f"http://127.0.0.1:{port}"
        try:
            lean = LeanClient(url)
            async with httpx.AsyncClient(base_url=url) as h:
                for path in ("/health", "/jobs", "/dashboard", "/jobs/99", "/openapi.json"):
                    mine, theirs = await lean.get(path), await h.get(path)
                    assert mine.status_code == theirs.status_code, path
                    assert mine.body == theirs.content, path
                    assert mine.headers["content-type"] == theirs.headers["content-type"], path
            await lean.aclose()
        finally:
            server.should_exit = True
            await task

    asyncio.run(go())
