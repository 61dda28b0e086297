"""The console server against real clients on loopback: assets, Host/Origin checks, the token,
rate limits, the slow-page policy and the token file.

The backend is three plain callables (a state dict, a config dict, a command recorder):
what is under test is the server; the daemon's side is tested in
tests/integration/test_console_e2e.py and test_console_browser.py.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import stat
import time
from collections.abc import AsyncIterator, Mapping
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import pytest
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed, InvalidStatus

from teleop.console.server import MAX_IN_FLIGHT, SEND_TIMEOUT_S, ConsoleServer, TokenBucket
from teleop.console.token import token_path
from teleop.settings import ConsoleSettings

TOKEN = "t" * 43


class Backend:
    """Records the commands the server hands on; answers like the service does."""

    def __init__(self, pad_bytes: int = 0) -> None:
        self.commands: list[tuple[str, dict[str, Any]]] = []
        self.builds = 0
        self.pad = "x" * pad_bytes
        self.transitions = 0  # what the service's metrics.transitions is to the server

    def snapshot(self) -> dict[str, Any]:
        self.builds += 1
        return {"type": "state", "t": time.time_ns() / 1e6, "n": self.builds, "pad": self.pad}

    @staticmethod
    def config() -> dict[str, Any]:
        return {"type": "config", "gain": {"min": 0.5, "max": 3.0, "step": 0.05}}

    async def command(self, cmd: str, args: Mapping[str, Any]) -> Mapping[str, Any]:
        self.commands.append((cmd, dict(args)))
        return {"ok": True, "state": "HALT", "message": f"did {cmd}"}


@asynccontextmanager
async def console(
    tmp: Path | None = None, pad_bytes: int = 0, **overrides: Any
) -> AsyncIterator[tuple[ConsoleServer, Backend]]:
    backend = Backend(pad_bytes)
    settings = ConsoleSettings(**{"port": 0, **overrides})
    server = ConsoleServer(
        settings,
        snapshot=backend.snapshot,
        config=backend.config,
        command=backend.command,
        changes=lambda: backend.transitions,
        token_file=token_path(tmp / "teleop.sock") if tmp is not None else None,
        token=TOKEN,
    )
    await server.start()
    try:
        yield server, backend
    finally:
        await server.close()


async def http_get(
    port: int, path: str, headers: Mapping[str, str] | None = None, host: str = "127.0.0.1"
) -> tuple[int, dict[str, str], bytes]:
    """One raw HTTP/1.1 GET (the Host header as given, or the server's address)."""
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    lines = [f"GET {path} HTTP/1.1"]
    all_headers = {"Host": f"{host}:{port}", **(headers or {})}
    lines += [f"{k}: {v}" for k, v in all_headers.items()]
    writer.write(("\r\n".join(lines) + "\r\n\r\n").encode())
    await writer.drain()
    if "Upgrade" in all_headers:
        data = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), 5.0)
    else:
        data = await asyncio.wait_for(reader.read(), 5.0)
    writer.close()
    head, _, body = data.partition(b"\r\n\r\n")
    status_line, *header_lines = head.decode().split("\r\n")
    parsed = {}
    for line in header_lines:
        key, _, value = line.partition(":")
        parsed[key.strip().lower()] = value.strip()
    return int(status_line.split()[1]), parsed, body


UPGRADE = {
    "Upgrade": "websocket",
    "Connection": "Upgrade",
    "Sec-WebSocket-Key": "dGhlIHNhbXBsZSBub25jZQ==",
    "Sec-WebSocket-Version": "13",
}


def ws_url(server: ConsoleServer) -> str:
    return f"ws://127.0.0.1:{server.port}/ws"


def origin(server: ConsoleServer) -> str:
    return f"http://127.0.0.1:{server.port}"


async def recv_type(ws: ClientConnection, kind: str, timeout_s: float = 5.0) -> dict[str, Any]:
    """The next message of ``kind`` (state messages in between are acknowledged, as the page
    does, and skipped)."""
    async with asyncio.timeout(timeout_s):
        while True:
            message: dict[str, Any] = json.loads(await ws.recv())
            if message.get("type") == "state":
                await ws.send(json.dumps({"type": "ack", "seq": message.get("n")}))
            if message.get("type") == kind:
                return message


def test_assets_are_served_from_the_package_with_a_strict_policy() -> None:
    """/, /console.js and /console.css come from the package with their types, a CSP that
    allows only this origin and no caching; anything else is 404."""

    async def body() -> None:
        async with console() as (server, _):
            status, headers, page = await http_get(server.port, "/")
            assert status == 200 and headers["content-type"].startswith("text/html")
            assert b"/console.js" in page and b"http" not in page.split(b"<body>")[0].replace(
                b"http-equiv", b""
            ), "the page must not load anything from another origin"
            csp = headers["content-security-policy"]
            assert "script-src 'self'" in csp and "frame-ancestors 'none'" in csp
            assert f"ws://127.0.0.1:{server.port}" in csp
            assert headers["x-frame-options"] == "DENY"
            assert headers["cache-control"] == "no-store"
            status, headers, script = await http_get(server.port, "/console.js")
            assert status == 200 and headers["content-type"].startswith("text/javascript")
            assert b"WebSocket" in script
            status, headers, _ = await http_get(server.port, "/console.css")
            assert status == 200 and headers["content-type"].startswith("text/css")
            status, _, _ = await http_get(server.port, "/../settings.toml")
            assert status == 404
            status, _, _ = await http_get(server.port, "/ws")
            assert status == 426, "a plain GET of the WebSocket endpoint asks for an upgrade"

    asyncio.run(body())


def test_a_foreign_host_header_is_refused() -> None:
    """A request naming another host (DNS rebinding: evil.example resolving to 127.0.0.1) is
    refused with 421, for the page and for the WebSocket; localhost is this server."""

    async def body() -> None:
        async with console() as (server, _):
            status, _, text = await http_get(server.port, "/", host="evil.example")
            assert status == 421 and b"DNS rebinding" in text
            status, _, _ = await http_get(server.port, "/", host="localhost")
            assert status == 200
            status, _, _ = await http_get(
                server.port, "/", host="127.0.0.1", headers={}
            )  # the bound address itself
            assert status == 200
            status, _, _ = await http_get(server.port, "/ws", UPGRADE, host="evil.example")
            assert status == 421
            assert server.stats.refused["host"] == 2
            status, _, _ = await http_get(server.port, "/ws", UPGRADE)
            assert status == 101, "the same handshake with this server's Host is accepted"
            with pytest.raises(InvalidStatus) as refused:
                async with connect(ws_url(server), additional_headers={"Host": "evil.example"}):
                    pass
            assert refused.value.response.status_code == 400, "two Host headers"

    asyncio.run(body())


def test_a_foreign_origin_is_refused() -> None:
    """Another site's page can neither open the WebSocket nor fetch the page (403); the
    console's own origin and a configured one can."""

    async def body() -> None:
        async with console(allowed_origins=("https://proxy.example",)) as (server, _):
            with pytest.raises(InvalidStatus) as refused:
                async with connect(ws_url(server), origin="http://evil.example"):  # type: ignore[arg-type]
                    pass
            assert refused.value.response.status_code == 403
            status, _, _ = await http_get(
                server.port, "/", headers={"Origin": "http://evil.example"}
            )
            assert status == 403
            async with connect(ws_url(server), origin=origin(server)) as ws:  # type: ignore[arg-type]
                assert (await recv_type(ws, "config"))["authorized"] is False
            async with connect(ws_url(server), origin="https://proxy.example") as ws:  # type: ignore[arg-type]
                await recv_type(ws, "config")
            async with connect(ws_url(server), origin=f"http://localhost:{server.port}") as ws:  # type: ignore[arg-type]
                await recv_type(ws, "config")

    asyncio.run(body())


def test_controls_need_the_token() -> None:
    """Without the token a command is refused and never reaches the daemon; a wrong token is
    refused and closes the connection (1008); the right one enables the controls."""

    async def body() -> None:
        async with console() as (server, backend):
            async with connect(ws_url(server), origin=origin(server)) as ws:  # type: ignore[arg-type]
                await ws.send(json.dumps({"type": "cmd", "id": 1, "cmd": "halt"}))
                reply = await recv_type(ws, "reply")
                assert reply["ok"] is False and "token" in reply["message"]
            async with connect(ws_url(server), origin=origin(server)) as ws:  # type: ignore[arg-type]
                await ws.send(json.dumps({"type": "auth", "token": "wrong"}))
                auth = await recv_type(ws, "auth")
                assert auth["ok"] is False and "wrong or missing token" in auth["message"]
                with pytest.raises(ConnectionClosed) as closed:
                    async with asyncio.timeout(5):
                        while True:
                            await ws.recv()
                assert closed.value.rcvd is not None and closed.value.rcvd.code == 1008
            assert backend.commands == []
            async with connect(ws_url(server), origin=origin(server)) as ws:  # type: ignore[arg-type]
                await ws.send(json.dumps({"type": "auth", "token": TOKEN}))
                assert (await recv_type(ws, "auth"))["ok"] is True
                await ws.send(json.dumps({"type": "cmd", "id": 7, "cmd": "halt"}))
                reply = await recv_type(ws, "reply")
                assert reply == {
                    "type": "reply",
                    "id": 7,
                    "cmd": "halt",
                    "ok": True,
                    "state": "HALT",
                    "message": "did halt",
                }
                await ws.send(json.dumps({"type": "cmd", "id": 8, "cmd": "gain", "value": 2.5}))
                assert (await recv_type(ws, "reply"))["ok"] is True
                for bad in (9.0, "2", float("nan"), None, True):
                    await ws.send(json.dumps({"type": "cmd", "id": 9, "cmd": "gain", "value": bad}))
                    assert (await recv_type(ws, "reply"))["ok"] is False, bad
                await ws.send(json.dumps({"type": "cmd", "id": 10, "cmd": "format_disk"}))
                assert "unknown command" in (await recv_type(ws, "reply"))["message"]
            assert backend.commands == [("halt", {}), ("gain", {"value": 2.5})]

    asyncio.run(body())


def test_wrong_tokens_are_rate_limited() -> None:
    """After max_auth_failures_per_min wrong tokens, even the right one is refused for the
    rest of the minute (guessing gets nowhere)."""

    async def body() -> None:
        async with console(max_auth_failures_per_min=3) as (server, _):
            for _ in range(3):
                async with connect(ws_url(server), origin=origin(server)) as ws:  # type: ignore[arg-type]
                    await ws.send(json.dumps({"type": "auth", "token": "guess"}))
                    assert (await recv_type(ws, "auth"))["ok"] is False
            async with connect(ws_url(server), origin=origin(server)) as ws:  # type: ignore[arg-type]
                await ws.send(json.dumps({"type": "auth", "token": TOKEN}))
                auth = await recv_type(ws, "auth")
                assert auth["ok"] is False and "too many wrong tokens" in auth["message"]
            assert server.stats.auth_failures == 3

    asyncio.run(body())


def test_commands_http_requests_and_pages_are_rate_limited() -> None:
    """A page may send command_burst commands at once and then commands_per_s; HTTP requests
    beyond the limit get 429; pages beyond max_clients get 503."""

    async def body() -> None:
        async with console(
            commands_per_s=0.5, command_burst=3, http_requests_per_s=2.0, max_clients=2
        ) as (server, backend):
            async with connect(ws_url(server), origin=origin(server)) as ws:  # type: ignore[arg-type]
                await ws.send(json.dumps({"type": "auth", "token": TOKEN}))
                await recv_type(ws, "auth")
                results = []
                for i in range(5):
                    await ws.send(json.dumps({"type": "cmd", "id": i, "cmd": "resume"}))
                    results.append((await recv_type(ws, "reply"))["ok"])
                assert results == [True, True, True, False, False]
                assert len(backend.commands) == 3
                async with connect(ws_url(server), origin=origin(server)):  # type: ignore[arg-type]
                    with pytest.raises(InvalidStatus) as busy:
                        async with connect(ws_url(server), origin=origin(server)):  # type: ignore[arg-type]
                            pass
                    assert busy.value.response.status_code in (503, 429)
            statuses = [(await http_get(server.port, "/console.css"))[0] for _ in range(8)]
            assert 429 in statuses, statuses

    asyncio.run(body())


def test_a_page_that_does_not_read_never_holds_up_the_others() -> None:
    """A page that stops reading gets no backlog: it has at most MAX_IN_FLIGHT states it never
    acknowledged, its one-slot box is overwritten (the drops counted), and the other page gets
    the state at the update rate all along."""

    async def body() -> None:
        async with console(pad_bytes=64 * 1024, update_rate_hz=50) as (server, _):
            slow = await connect(ws_url(server), origin=origin(server), max_size=None)  # type: ignore[arg-type]
            # Stop reading at the TCP level: the server's writes back up into the kernel's
            # buffers (64 KiB states fill them in a few frames), then into its own.
            slow.transport.pause_reading()
            async with connect(ws_url(server), origin=origin(server), max_size=None) as fast:  # type: ignore[arg-type]
                await recv_type(fast, "config")
                start = time.monotonic()
                built = server.stats.frames_built
                states = 0
                while time.monotonic() - start < SEND_TIMEOUT_S + 1.5:
                    message = json.loads(await asyncio.wait_for(fast.recv(), 5.0))
                    if message.get("type") == "state":
                        states += 1
                        await fast.send(json.dumps({"type": "ack", "seq": message["n"]}))
                built = server.stats.frames_built - built
            slow.transport.abort()
            # The fast page got (nearly) every state the server built meanwhile, however many
            # the machine let it build: nothing waited for the slow page.
            assert states >= 0.8 * built - 2 and built > 10, (states, built)
            assert server.stats.frames_dropped > 0, server.stats

    asyncio.run(body())


def test_a_page_that_does_not_acknowledge_gets_no_backlog() -> None:
    """A page gets at most MAX_IN_FLIGHT states it has not acknowledged (a browser queues
    whatever arrives, so only this keeps a starved page from falling seconds behind); after
    an acknowledgement it gets the newest state, not the ones it missed."""

    async def body() -> None:
        async with console(update_rate_hz=50) as (server, backend):
            async with connect(ws_url(server), origin=origin(server)) as ws:  # type: ignore[arg-type]
                await recv_type(ws, "config")
                states: list[dict[str, Any]] = []
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(0.6):
                        while True:
                            states.append(json.loads(await ws.recv()))
                assert len(states) == MAX_IN_FLIGHT, [m.get("n") for m in states]
                built = backend.builds
                await ws.send(json.dumps({"type": "ack", "seq": states[0]["n"]}))
                newest = json.loads(await asyncio.wait_for(ws.recv(), 5.0))
                assert newest["n"] >= built - 1 > states[-1]["n"] + 10, (newest["n"], built)
            assert server.stats.frames_dropped > 10

    asyncio.run(body())


def test_a_safety_transition_goes_out_at_once() -> None:
    """Between two ticks, a safety transition (the changes counter moving) sends the state
    within a few poll periods, not at the next tick."""

    async def body() -> None:
        async with console(update_rate_hz=1) as (server, backend):
            async with connect(ws_url(server), origin=origin(server)) as ws:  # type: ignore[arg-type]
                await recv_type(ws, "state", timeout_s=5.0)  # in step with the 1 s ticks
                await asyncio.sleep(0.2)
                changed = time.monotonic()
                backend.transitions += 1
                await recv_type(ws, "state", timeout_s=5.0)
                took = time.monotonic() - changed
            # a tick would have come 0.8 s later; allow the machine some load
            assert took < 0.4, f"the state took {took:.3f} s after the transition"

    asyncio.run(body())


def test_the_token_file_is_private_and_removed_at_close(tmp_path: Path) -> None:
    """The token file is written with mode 0600 next to the control socket, holds the URL
    with the token, and is gone after close()."""

    async def body() -> None:
        async with console(tmp_path) as (server, _):
            path = tmp_path / "teleop.token"
            assert server.token_file == path
            info = os.stat(path)
            assert stat.S_IMODE(info.st_mode) == 0o600
            content = json.loads(path.read_text())
            assert content["token"] == TOKEN and content["url"] == server.url
            assert server.url.endswith(f"/#token={TOKEN}")
        assert not (tmp_path / "teleop.token").exists()

    asyncio.run(body())


def test_token_bucket_refills_at_its_rate() -> None:
    """A bucket of burst 2 at 1/s gives 2 at once, then one per second."""
    bucket = TokenBucket(1.0, 2.0, now=0.0)
    assert [bucket.take(0.0) for _ in range(3)] == [True, True, False]
    assert bucket.take(0.5) is False
    assert bucket.take(1.0) is True
    assert bucket.take(1.0) is False
