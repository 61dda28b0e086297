"""The operator control channel over a real Unix socket in a temporary directory."""

from __future__ import annotations

import asyncio
import json
import os
import socket
import stat
import subprocess
import tempfile
from collections.abc import Awaitable, Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

import pytest

from teleop.control import (
    MAX_REQUEST_BYTES,
    ControlError,
    ControlServer,
    DaemonNotRunningError,
    Handler,
    RequestError,
    default_socket_path,
    parse_request,
    send_command,
)
from teleop.errors import TeleopError

pytestmark = pytest.mark.integration


@pytest.fixture
def sock_path() -> Iterator[Path]:
    """A socket path in a fresh short directory (Unix socket paths are limited to 107 bytes)."""
    with tempfile.TemporaryDirectory(prefix="tctl-", dir="/tmp") as tmp:
        yield Path(tmp) / "teleop.sock"


class Recorder:
    """A handler that records commands and answers like the daemon would."""

    def __init__(self) -> None:
        self.calls: list[str] = []

    def __call__(self, cmd: str) -> dict[str, Any]:
        self.calls.append(cmd)
        state = {"halt": "HALT", "resume": "RUN", "reset": "HALT", "status": "RUN"}[cmd]
        return {"ok": True, "state": state, "message": f"did {cmd}", "extra": [1, 2]}


def serve(
    path: Path,
    handler: Handler,
    body: Callable[[ControlServer], Awaitable[Any]],
    **kwargs: Any,
) -> Any:
    """Run ``body(server)`` with a started server and close it afterwards."""

    async def main() -> Any:
        server = ControlServer(path, handler, **kwargs)
        await server.start()
        try:
            return await body(server)
        finally:
            await server.close()

    return asyncio.run(main())


async def raw_exchange(path: Path, payload: bytes, count: int | None = 1) -> list[Any]:
    """Send raw bytes on a new connection; return up to ``count`` JSON answers (None: until EOF)."""
    reader, writer = await asyncio.open_unix_connection(os.fspath(path))
    try:
        writer.write(payload)
        await writer.drain()
        answers: list[Any] = []
        while count is None or len(answers) < count:
            line = await asyncio.wait_for(reader.readline(), 5.0)
            if not line:
                break
            answers.append(json.loads(line))
        return answers
    finally:
        writer.close()
        await writer.wait_closed()


def test_commands_round_trip_with_sync_client(sock_path: Path) -> None:
    """Each of halt/resume/reset/status reaches the handler and its answer comes back."""
    rec = Recorder()

    async def body(server: ControlServer) -> list[dict[str, Any]]:
        return [
            await asyncio.to_thread(send_command, sock_path, cmd)
            for cmd in ("status", "halt", "resume", "reset")
        ]

    answers = serve(sock_path, rec, body)
    assert rec.calls == ["status", "halt", "resume", "reset"]
    assert answers[1] == {"ok": True, "state": "HALT", "message": "did halt", "extra": [1, 2]}
    assert [a["state"] for a in answers] == ["RUN", "HALT", "RUN", "HALT"]


def test_async_handler_and_refusal_pass_through(sock_path: Path) -> None:
    """An async handler's refusal (ok false) reaches the client with its message."""

    async def handler(cmd: str) -> Mapping[str, Any]:
        await asyncio.sleep(0)
        return {"ok": False, "state": "PROTECTIVE_STOP", "message": f"{cmd} refused: reset first"}

    async def body(server: ControlServer) -> dict[str, Any]:
        return await asyncio.to_thread(send_command, sock_path, "resume")

    answer = serve(sock_path, handler, body)
    assert answer == {
        "ok": False,
        "state": "PROTECTIVE_STOP",
        "message": "resume refused: reset first",
    }


def test_socket_is_private_and_removed_on_close(sock_path: Path) -> None:
    """The socket file is a socket with mode 0600 while serving and is gone after close()."""

    async def body(server: ControlServer) -> int:
        info = os.stat(sock_path)
        assert stat.S_ISSOCK(info.st_mode)
        assert server.serving
        return stat.S_IMODE(info.st_mode)

    assert serve(sock_path, Recorder(), body) == 0o600
    assert not sock_path.exists()
    assert list(sock_path.parent.iterdir()) == [], "no temporary socket left behind"


def test_garbage_gets_clear_errors_and_never_reaches_the_handler(sock_path: Path) -> None:
    """Bad requests are answered with ok false and a precise message, on one connection."""
    rec = Recorder()
    cases: list[tuple[bytes, str]] = [
        (b"this is not json", "invalid JSON: Expecting value at column 1"),
        (b"[1, 2]", 'request must be a JSON object like {"cmd": "status"}, not an array'),
        (b'"halt"', 'request must be a JSON object like {"cmd": "status"}, not a string'),
        (
            b'{"command": "halt"}',
            'request needs a string "cmd"; one of halt, resume, reset, status',
        ),
        (
            b'{"cmd": 3}',
            'request needs a string "cmd"; one of halt, resume, reset, status (got a number)',
        ),
        (
            b'{"cmd": ["halt"]}',
            'request needs a string "cmd"; one of halt, resume, reset, status (got an array)',
        ),
        (
            b'{"cmd": "selfdestruct"}',
            "unknown command 'selfdestruct'; expected one of halt, resume, reset, status",
        ),
        (
            b'{"cmd": "halt", "force": true}',
            "unknown field 'force' in request; only \"cmd\" is allowed",
        ),
        (b'{"cmd": "status", "cmd": "halt"}', "invalid request: field 'cmd' appears twice"),
        (b'{"cmd": "halt", "x": NaN}', "invalid JSON: NaN is not JSON"),
        (b"\xff\xfe", "request is not valid UTF-8 (byte 0xff at offset 0: invalid start byte)"),
        (b'{"cmd": "halt"}\x00', "request contains a NUL byte at offset 15"),
        (b"   ", 'empty request; send a JSON object like {"cmd": "status"}'),
        (b"", 'empty request; send a JSON object like {"cmd": "status"}'),
        (
            b"[" * 3000,
            'request nested more than 32 levels deep; send a JSON object like {"cmd": "status"}',
        ),
        (
            b'{"cmd": "' + b"x" * 200 + b'"}',
            "unknown command 'xxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxx...'; expected one of halt, "
            "resume, reset, status",
        ),
    ]
    payload = b"".join(line + b"\n" for line, _ in cases) + b'{"cmd": "status"}\r\n'

    async def body(server: ControlServer) -> list[Any]:
        return await raw_exchange(sock_path, payload, count=len(cases) + 1)

    answers = serve(sock_path, rec, body)
    for (line, expected), answer in zip(cases, answers, strict=False):
        assert answer == {"ok": False, "state": None, "message": expected}, line[:60]
    assert answers[-1]["ok"] is True, "the connection still serves after all of them"
    assert rec.calls == ["status"], "only the valid request reached the handler"


def test_brackets_inside_strings_do_not_count_as_nesting() -> None:
    """Many brackets in a string are not nesting: the command is judged on its own."""
    answer = parse_error(b'{"cmd": "' + b"[" * 100 + b'"}')
    assert answer.startswith("unknown command '[[[[")
    assert parse_error(b'{"a": ' * 33 + b"1" + b"}" * 33).startswith("request nested more than")
    assert parse_request(b' {"cmd": "halt"} \r\n') == "halt"


def parse_error(line: bytes) -> str:
    """The message `parse_request` refuses ``line`` with."""
    with pytest.raises(RequestError) as info:
        parse_request(line)
    return str(info.value)


def test_oversized_line_is_refused_and_server_keeps_serving(sock_path: Path) -> None:
    """A request over 4 KiB gets an error and a closed connection; a 4 KiB one is fine."""
    rec = Recorder()
    exact = b'{"cmd": "status"' + b" " * (MAX_REQUEST_BYTES - 17) + b"}"
    assert len(exact) == MAX_REQUEST_BYTES

    async def body(server: ControlServer) -> tuple[list[Any], list[Any], list[Any]]:
        big = await raw_exchange(
            sock_path, b'{"cmd": "' + b"x" * 5000 + b'"}\n' + b'{"cmd": "halt"}\n', count=None
        )
        ok = await raw_exchange(sock_path, exact + b"\n")
        after = await raw_exchange(sock_path, b'{"cmd": "halt"}\n')
        return big, ok, after

    big, ok, after = serve(sock_path, rec, body)
    assert big == [
        {"ok": False, "state": None, "message": "request longer than 4096 bytes; closing"}
    ], "the connection is closed after the error: the halt behind it is not read"
    assert ok[0]["ok"] is True
    assert after[0]["state"] == "HALT"
    assert rec.calls == ["status", "halt"]


def test_oversized_stream_still_gets_its_answer(sock_path: Path) -> None:
    """A client still sending a huge line reads the refusal and then EOF, not a reset."""
    big = b"x" * 600_000 + b"\n"

    def client() -> bytes:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
            sock.settimeout(10.0)
            sock.connect(os.fspath(sock_path))
            sock.sendall(big)
            data = b""
            while chunk := sock.recv(65536):
                data += chunk
            return data

    async def body(server: ControlServer) -> bytes:
        return await asyncio.to_thread(client)

    data = serve(sock_path, Recorder(), body)
    assert [json.loads(line) for line in data.splitlines()] == [
        {"ok": False, "state": None, "message": "request longer than 4096 bytes; closing"}
    ]


def test_silent_and_half_line_clients_time_out(sock_path: Path) -> None:
    """A client that sends nothing, or half a line, is answered with a timeout and dropped."""

    async def body(server: ControlServer) -> tuple[list[Any], list[Any], dict[str, Any]]:
        silent = await raw_exchange(sock_path, b"", count=None)
        half = await raw_exchange(sock_path, b'{"cmd": "ha', count=None)
        # Meanwhile the server still answers others.
        fine = await asyncio.to_thread(send_command, sock_path, "status")
        return silent, half, fine

    silent, half, fine = serve(sock_path, Recorder(), body, read_timeout_s=0.2)
    expected = [
        {"ok": False, "state": None, "message": "timed out: no complete request within 0.2 s"}
    ]
    assert silent == expected
    assert half == expected
    assert fine["ok"] is True


def test_unterminated_last_line_is_answered(sock_path: Path) -> None:
    """A request without a newline followed by a half-close is still answered."""

    async def body(server: ControlServer) -> bytes:
        reader, writer = await asyncio.open_unix_connection(os.fspath(sock_path))
        writer.write(b'{"cmd": "status"}')
        writer.write_eof()
        data = await asyncio.wait_for(reader.read(), 5.0)
        writer.close()
        await writer.wait_closed()
        return data

    data = serve(sock_path, Recorder(), body)
    assert json.loads(data)["message"] == "did status"


def test_handler_errors_and_slowness_are_reported(sock_path: Path) -> None:
    """A handler that raises, hangs or returns junk yields ok false; the server survives."""

    async def handler(cmd: str) -> Mapping[str, Any]:
        if cmd == "halt":
            raise RuntimeError("writer thread gone")
        if cmd == "reset":
            await asyncio.sleep(10)
        if cmd == "resume":
            return {"ok": True, "state": object(), "message": "x"}
        return {"ok": True, "state": "RUN", "message": "fine"}

    async def body(server: ControlServer) -> list[dict[str, Any]]:
        return [
            await asyncio.to_thread(send_command, sock_path, cmd, 5.0)
            for cmd in ("halt", "reset", "resume", "status")
        ]

    halt, reset, resume, status = serve(sock_path, handler, body, handler_timeout_s=0.2)
    assert halt["ok"] is False
    assert halt["message"] == "internal error handling 'halt': RuntimeError: writer thread gone"
    assert reset == {
        "ok": False,
        "state": None,
        "message": "the daemon did not answer 'reset' within 0.2 s",
    }
    assert resume["ok"] is False and "not JSON-able" in resume["message"]
    assert status["message"] == "fine"


def test_handler_reply_is_normalised(sock_path: Path) -> None:
    """A handler reply without ok/state/message is completed with ok false and empty fields."""

    def handler(cmd: str) -> Mapping[str, Any]:
        return {"detail": 5}

    async def body(server: ControlServer) -> dict[str, Any]:
        return await asyncio.to_thread(send_command, sock_path, "status")

    assert serve(sock_path, handler, body) == {
        "detail": 5,
        "ok": False,
        "state": None,
        "message": "",
    }


def test_concurrent_clients_each_get_their_answer(sock_path: Path) -> None:
    """Six clients at once each get the answer to their own command."""
    rec = Recorder()
    cmds = ["halt", "resume", "reset", "status", "halt", "status"]

    async def body(server: ControlServer) -> list[dict[str, Any]]:
        return list(
            await asyncio.gather(*(asyncio.to_thread(send_command, sock_path, c) for c in cmds))
        )

    answers = serve(sock_path, rec, body)
    assert [a["message"] for a in answers] == [f"did {c}" for c in cmds]
    assert sorted(rec.calls) == sorted(cmds)


def test_too_many_clients_are_told_busy(sock_path: Path) -> None:
    """Beyond max_clients open connections, a new client is answered 'busy' and closed."""

    async def body(server: ControlServer) -> list[Any]:
        first = await asyncio.open_unix_connection(os.fspath(sock_path))
        first[1].write(b'{"cmd": "status"}\n')  # answered: its handler task is registered
        assert json.loads(await asyncio.wait_for(first[0].readline(), 5.0))["ok"] is True
        try:
            return await raw_exchange(sock_path, b'{"cmd": "status"}\n', count=None)
        finally:
            first[1].close()
            await first[1].wait_closed()

    answers = serve(sock_path, Recorder(), body, max_clients=1)
    assert answers == [{"ok": False, "state": None, "message": "busy: already 1 clients connected"}]


NOBODY = 65534
SYSTEM_PYTHON = Path("/usr/bin/python3")
CLIENT = """
import socket, sys
sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
sock.settimeout(5.0)
try:
    sock.connect(sys.argv[1])
except PermissionError:
    print("EACCES")
    raise SystemExit(0)
sock.sendall(b'{"cmd": "halt"}\\n')
print(sock.makefile("rb").readline().decode().strip())
"""


def _as_nobody(path: Path) -> str:
    """What a client running as uid 65534 gets when it sends halt to ``path``."""
    result = subprocess.run(
        [os.fspath(SYSTEM_PYTHON), "-I", "-c", CLIENT, os.fspath(path)],
        user=NOBODY,
        capture_output=True,
        text=True,
        timeout=20,
        check=True,
        cwd="/",
    )
    return result.stdout.strip()


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to run a client as another user")
@pytest.mark.skipif(not SYSTEM_PYTHON.exists(), reason="needs /usr/bin/python3 for that client")
@pytest.mark.parametrize("loop", ["asyncio", "uvloop"])
def test_other_users_cannot_command_the_daemon(sock_path: Path, loop: str) -> None:
    """Another uid is refused by the socket's mode 0600, and by its peer uid if that is loosened.

    Only the daemon's user (and root) may command it; the handler never sees another uid's halt.
    """
    rec = Recorder()
    os.chmod(sock_path.parent, 0o755)  # the client must reach the socket file itself

    async def body(server: ControlServer) -> tuple[str, str, dict[str, Any]]:
        by_mode = await asyncio.to_thread(_as_nobody, sock_path)
        os.chmod(sock_path, 0o666)  # an administrator loosened the mode
        by_peer = await asyncio.to_thread(_as_nobody, sock_path)
        own = await asyncio.to_thread(send_command, sock_path, "status")
        return by_mode, by_peer, own

    async def main() -> tuple[str, str, dict[str, Any]]:
        server = ControlServer(sock_path, rec)
        await server.start()
        try:
            return await body(server)
        finally:
            await server.close()

    if loop == "uvloop":
        uvloop = pytest.importorskip("uvloop")
        with asyncio.Runner(loop_factory=uvloop.new_event_loop) as runner:
            by_mode, by_peer, own = runner.run(main())
    else:
        by_mode, by_peer, own = asyncio.run(main())
    assert by_mode == "EACCES"
    assert json.loads(by_peer) == {
        "ok": False,
        "state": None,
        "message": f"permission denied: uid {NOBODY} may not command this daemon",
    }
    assert own["ok"] is True
    assert rec.calls == ["status"], "the other user's halt never reached the handler"


def test_no_daemon_raises_daemon_not_running(sock_path: Path) -> None:
    """Without a daemon the client raises DaemonNotRunningError, a ConnectionError."""
    with pytest.raises(DaemonNotRunningError, match="does not exist") as info:
        send_command(sock_path, "status")
    assert isinstance(info.value, ConnectionError) and isinstance(info.value, TeleopError)
    # A stale socket file (bound, never listening) is refused too.
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(os.fspath(sock_path))
    stale.close()
    with pytest.raises(DaemonNotRunningError, match="stale socket"):
        send_command(sock_path, "status")


def test_client_validates_command_and_path() -> None:
    """The client refuses unknown commands and over-long paths before connecting."""
    with pytest.raises(ValueError, match="unknown command 'dance'"):
        send_command("/tmp/whatever.sock", "dance")
    with pytest.raises(ControlError, match="longer than 107 bytes"):
        send_command("/tmp/" + "x" * 120 + ".sock", "status")


def test_client_times_out_on_a_mute_daemon(sock_path: Path) -> None:
    """A daemon that accepts but never answers makes the client fail after its timeout."""

    async def handler(cmd: str) -> Mapping[str, Any]:
        await asyncio.sleep(30)
        return {}

    async def body(server: ControlServer) -> str:
        with pytest.raises(ControlError) as info:
            await asyncio.to_thread(send_command, sock_path, "status", 0.3)
        return str(info.value)

    message = serve(sock_path, handler, body, handler_timeout_s=30)
    assert message == "the daemon did not answer 'status' within 0.3 s"
    assert not isinstance(ControlError("x"), ConnectionError)


def test_start_replaces_stale_socket_but_refuses_live_one_and_files(sock_path: Path) -> None:
    """A stale socket is replaced; a live server or a regular file at the path is refused."""
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(os.fspath(sock_path))
    stale.close()

    async def body(server: ControlServer) -> str:
        second = ControlServer(sock_path, Recorder())
        with pytest.raises(ControlError) as info:
            await second.start()
        assert not second.serving
        # The first server is untouched by the failed second start.
        answer = await asyncio.to_thread(send_command, sock_path, "status")
        assert answer["ok"] is True
        return str(info.value)

    message = serve(sock_path, Recorder(), body)
    assert message == f"another teleop daemon is already listening on {str(sock_path)!r}"

    sock_path.write_text("precious")

    async def start_on_file() -> None:
        with pytest.raises(ControlError, match="is not a socket; refusing to replace it"):
            await ControlServer(sock_path, Recorder()).start()

    asyncio.run(start_on_file())
    assert sock_path.read_text() == "precious"


def test_start_errors_for_bad_paths(sock_path: Path) -> None:
    """A missing directory or an over-long path fails start() with a clear ControlError."""

    async def main() -> None:
        with pytest.raises(ControlError, match="is missing"):
            await ControlServer(sock_path.parent / "nope" / "t.sock", Recorder()).start()
        with pytest.raises(ControlError, match="longer than 107 bytes"):
            await ControlServer(sock_path.parent / ("x" * 120), Recorder()).start()

    asyncio.run(main())


def test_close_is_idempotent_and_spares_a_successor_socket(sock_path: Path) -> None:
    """close() twice is fine, and it never deletes a socket another server put at the path."""

    async def main() -> bool:
        first = ControlServer(sock_path, Recorder())
        await first.start()
        os.unlink(sock_path)  # an admin removed it and a new daemon took the path
        async with ControlServer(sock_path, Recorder()) as second:
            await first.close()
            await first.close()
            alive = await asyncio.to_thread(sock_path.exists)
            answer = await asyncio.to_thread(send_command, sock_path, "status")
            assert answer["ok"] is True and second.serving
        return alive

    assert asyncio.run(main()) is True
    assert not sock_path.exists()


def test_close_ends_open_connections(sock_path: Path) -> None:
    """close() ends a client that is connected and idle; the client sees EOF."""

    async def main() -> bytes:
        server = ControlServer(sock_path, Recorder(), read_timeout_s=30)
        await server.start()
        reader, writer = await asyncio.open_unix_connection(os.fspath(sock_path))
        writer.write(b'{"cmd": "status"}\n')
        assert json.loads(await asyncio.wait_for(reader.readline(), 5.0))["ok"] is True
        await asyncio.wait_for(server.close(), 5.0)
        data = await asyncio.wait_for(reader.read(), 5.0)
        writer.close()
        await writer.wait_closed()
        return data

    assert asyncio.run(main()) == b""


def test_default_socket_path(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """The default path is in $XDG_RUNTIME_DIR when it exists, else /tmp/teleop-<uid>.sock."""
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    assert default_socket_path() == tmp_path / "teleop.sock"
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path / "missing"))
    assert default_socket_path() == Path(f"/tmp/teleop-{os.getuid()}.sock")
    monkeypatch.delenv("XDG_RUNTIME_DIR")
    assert default_socket_path() == Path(f"/tmp/teleop-{os.getuid()}.sock")
