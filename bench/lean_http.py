"""A minimal HTTP/1.1 GET client on asyncio streams, for load generators that share the machine they measure.

bench_rest_load.py's 200 pollers stand for dashboards and scripts on other machines, yet run on the two cores the
job under test needs: with one httpx.AsyncClient each they took 16-17 % of the machine, twice what the api spent
answering them. This client does what a poller's connection must and nothing more: one keep-alive connection,
the request line and Host header, the status line and headers parsed, the whole body read (Content-Length or
chunked), a reconnect when the server closed an idle connection. Plain HTTP on a loopback or LAN address only.
"""

from __future__ import annotations

import asyncio
from collections.abc import Coroutine
from dataclasses import dataclass
from typing import Any, TypeVar
from urllib.parse import urlsplit

import uvloop

T = TypeVar("T")


def run(main: Coroutine[Any, Any, T]) -> T:
    """Run pollers to completion on uvloop's event loop (C, the one the api's uvicorn runs on; installed with it):
    its per-request work is cheaper than asyncio's pure-Python loop, so the clients, which stand for other
    machines, take less of the machine they measure."""
    return uvloop.run(main)


class HTTPClientError(Exception):
    """The server's answer could not be read as HTTP/1.1."""


@dataclass(frozen=True)
class Response:
    status_code: int
    headers: dict[str, str]  # names lower-cased; a repeated header keeps its last value
    body: bytes


class LeanClient:
    """GETs over one keep-alive connection to `base_url` (http://host:port), opened on first use."""

    def __init__(self, base_url: str, timeout: float = 30.0) -> None:
        url = urlsplit(base_url)
        if url.scheme != "http" or not url.hostname:
            raise ValueError(f"LeanClient speaks plain http to host:port, not {base_url!r}")
        self._host, self._port = url.hostname, url.port or 80
        self._host_header = f"{self._host}:{self._port}".encode()
        self._timeout = timeout
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None

    async def get(self, path: str, headers: dict[str, str] | None = None) -> Response:
        request = b"GET " + path.encode() + b" HTTP/1.1\r\nHost: " + self._host_header + b"\r\n"
        for name, value in (headers or {}).items():
            request += f"{name}: {value}\r\n".encode()
        request += b"\r\n"
        reused = self._writer is not None
        # (asyncio.timeout, not wait_for: no task made per request)
        try:
            async with asyncio.timeout(self._timeout):
                return await self._exchange(request)
        except (ConnectionError, asyncio.IncompleteReadError):
            await self.aclose()
            if not reused:
                raise
        # the server closed the idle connection we reused (its keep-alive timeout): once more on a new one
        async with asyncio.timeout(self._timeout):
            return await self._exchange(request)

    async def _exchange(self, request: bytes) -> Response:
        if self._writer is None:
            self._reader, self._writer = await asyncio.open_connection(self._host, self._port)
        assert self._reader is not None
        self._writer.write(request)
        head = await self._reader.readuntil(b"\r\n\r\n")
        lines = head[:-4].split(b"\r\n")
        parts = lines[0].split(b" ", 2)
        if len(parts) < 2 or not parts[0].startswith(b"HTTP/1.") or not parts[1].isdigit():
            raise HTTPClientError(f"not an HTTP/1.1 status line: {lines[0][:80]!r}")
        headers: dict[str, str] = {}
        for line in lines[1:]:
            name, sep, value = line.partition(b":")
            if not sep:
                raise HTTPClientError(f"malformed header line: {line[:80]!r}")
            headers[name.strip().lower().decode("latin-1")] = value.strip().decode("latin-1")
        if headers.get("transfer-encoding", "").lower() == "chunked":
            body = await self._read_chunked()
        else:
            body = await self._reader.readexactly(int(headers.get("content-length", "0")))
        if headers.get("connection", "").lower() == "close":
            await self.aclose()
        return Response(int(parts[1]), headers, body)

    async def _read_chunked(self) -> bytes:
        assert self._reader is not None
        chunks = []
        while True:
            size = int((await self._reader.readuntil(b"\r\n")).split(b";", 1)[0].strip(), 16)
            if size == 0:
                while await self._reader.readuntil(b"\r\n") != b"\r\n":  # trailers, then the blank line
                    pass
                return b"".join(chunks)
            chunks.append(await self._reader.readexactly(size))
            await self._reader.readexactly(2)

    async def aclose(self) -> None:
        writer, self._reader, self._writer = self._writer, None, None
        if writer is not None:
            writer.close()
            try:
                await writer.wait_closed()
            except (ConnectionError, OSError):
                pass
