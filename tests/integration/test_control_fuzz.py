"""Fuzzing the control socket: every malformed request line gets a JSON error and nothing else.

One control server for the module, on a Unix socket in a temporary directory, served from its
own thread and event loop (uvloop when installed, as the daemon runs), with the daemon's real
command handler: `Service._on_control` of a `Service` built with the in-process simulated arms
(it is never started, so no arm, tracking service or recording is involved). A spy in front of
the handler records every command that reaches it.

For each generated request line (random bytes, deep nesting, wrong types, unknown commands,
extra or duplicate fields, invalid UTF-8, NUL bytes, empty and oversized lines, ...):

- the server answers with one JSON line ``{"ok": false, "state": null, "message": "..."}``;
- on the same connection it then answers a valid ``status`` (except after an oversized line,
  which closes the connection), and on a new connection too;
- only those ``status`` requests reach the handler, and the watchdog's state never changes;
- nothing is logged at error level or with a traceback, and the event loop reports no
  unhandled exception.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import shutil
import socket
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

from teleop.control import COMMANDS, MAX_REQUEST_BYTES, ControlServer
from teleop.service import Service
from teleop.settings import settings_from_dict

pytestmark = pytest.mark.integration

STATUS = b'{"cmd": "status"}'
IO_TIMEOUT_S = 10.0


# ----------------------------------------------------------------------------- the server


class Daemon:
    """The control server under test and what it was seen doing."""

    def __init__(self, path: Path, service: Service) -> None:
        self.path = path
        self.service = service
        self.calls: list[str] = []  # every command that reached the handler
        self.problems: list[str] = []  # error logs and loop exceptions

    def __repr__(self) -> str:  # hypothesis prints the fixture with a failing example
        return f"Daemon({str(self.path)!r}, {len(self.calls)} calls, problems={self.problems})"


class _ProblemLog(logging.Handler):
    """Keeps every record at error level or above, or carrying a traceback."""

    def __init__(self, sink: list[str]) -> None:
        super().__init__(logging.DEBUG)
        self.sink = sink

    def emit(self, record: logging.LogRecord) -> None:
        if record.levelno >= logging.ERROR or record.exc_info:
            self.sink.append(f"{record.name} {record.levelname}: {record.getMessage()}")


def _new_loop() -> asyncio.AbstractEventLoop:
    try:
        import uvloop
    except ImportError:
        return asyncio.new_event_loop()
    return uvloop.new_event_loop()


@pytest.fixture(scope="module")
def daemon() -> Iterator[Daemon]:
    """A control server with the daemon's real handler, on its own loop in a thread."""
    tmp = Path(tempfile.mkdtemp(prefix="tfuzz-", dir="/tmp"))
    path = tmp / "teleop.sock"
    built = settings_from_dict(
        {
            "arms": {"left": {"backend": "sim"}, "right": {"backend": "sim"}},
            "recording": {"enabled": False},
            "mapping": {"calibration_dir": str(tmp / "calibration")},
            "control": {"socket": str(path)},
        }
    )
    service = Service(built, install_signal_handlers=False, control_path=str(path))
    state = Daemon(path=path, service=service)

    async def handler(cmd: str) -> dict[str, Any]:
        state.calls.append(cmd)
        return await service._on_control(cmd)

    loop = _new_loop()
    loop.set_exception_handler(
        lambda _loop, context: state.problems.append(f"loop: {context.get('message')!r}")
    )
    server = ControlServer(path, handler, read_timeout_s=5.0)
    log_handler = _ProblemLog(state.problems)
    root = logging.getLogger()
    root.addHandler(log_handler)
    started = threading.Event()
    stop: asyncio.Event | None = None

    async def serve() -> None:
        nonlocal stop
        stop = asyncio.Event()
        await server.start()
        started.set()
        try:
            await stop.wait()
        finally:
            await server.close()

    thread = threading.Thread(target=lambda: loop.run_until_complete(serve()), daemon=True)
    thread.start()
    try:
        assert started.wait(IO_TIMEOUT_S), "the control server did not start"
        yield state
    finally:
        if stop is not None:
            loop.call_soon_threadsafe(stop.set)
        thread.join(IO_TIMEOUT_S)
        loop.close()
        root.removeHandler(log_handler)
        shutil.rmtree(tmp, ignore_errors=True)


def exchange(path: Path, payload: bytes) -> list[Any]:
    """Send ``payload``, end our side, and return every reply line (parsed) until EOF."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        sock.settimeout(IO_TIMEOUT_S)
        sock.connect(os.fspath(path))
        sock.sendall(payload)
        sock.shutdown(socket.SHUT_WR)
        data = b""
        while chunk := sock.recv(65536):
            data += chunk
    assert not data or data.endswith(b"\n"), f"a reply line is incomplete: {data[-80:]!r}"
    return [json.loads(line) for line in data.split(b"\n")[:-1]]


# --------------------------------------------------------------------------- the oracle


def is_valid_request(line: bytes) -> bool:
    """The protocol, stated independently of the server: one object, only a known ``cmd``."""
    if len(line) > MAX_REQUEST_BYTES or b"\x00" in line:
        return False
    try:
        request = json.loads(
            line.decode("utf-8"), object_pairs_hook=lambda pairs: ("object", pairs)
        )
    except (ValueError, RecursionError):
        return False
    if not (isinstance(request, tuple) and request[0] == "object"):
        return False
    pairs = request[1]
    return len(pairs) == 1 and pairs[0][0] == "cmd" and pairs[0][1] in COMMANDS


# ------------------------------------------------------------------------ the requests

VALID = [json.dumps({"cmd": c}).encode() for c in COMMANDS] + [b'{"cmd":"halt"}']
json_scalars = st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20)
json_values = st.recursive(
    json_scalars,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner),
    max_leaves=12,
)
not_a_command = st.text(max_size=40).filter(lambda text: text not in COMMANDS)


@st.composite
def inserted(draw: st.DrawFn, junk: st.SearchStrategy[bytes]) -> bytes:
    """A valid request with ``junk`` inserted somewhere."""
    base = draw(st.sampled_from(VALID))
    at = draw(st.integers(0, len(base)))
    return base[:at] + draw(junk) + base[at:]


@st.composite
def mutated(draw: st.DrawFn) -> bytes:
    """A valid request with one byte replaced, deleted, or cut short."""
    base = bytearray(draw(st.sampled_from(VALID)))
    at = draw(st.integers(0, len(base) - 1))
    how = draw(st.sampled_from(["replace", "delete", "truncate"]))
    if how == "replace":
        base[at] = draw(st.integers(0, 255))
        return bytes(base)
    if how == "delete":
        return bytes(base[:at] + base[at + 1 :])
    return bytes(base[:at])


deep = st.builds(
    lambda opener, depth, closed: opener * depth + (b"1" + b"]" * depth if closed else b""),
    st.sampled_from([b"[", b"{", b'{"a":', b'{"cmd":', b"[{}, "]),
    st.integers(2, 6000),
    st.booleans(),
)
oversized = st.builds(
    lambda pad, tail: b'{"cmd": "status"' + b" " * pad + b"}" + tail,
    st.integers(MAX_REQUEST_BYTES - 16, 3 * MAX_REQUEST_BYTES),
    st.sampled_from([b"", b"\r"]),
)
invalid_utf8 = inserted(
    st.sampled_from(
        [b"\xff", b"\xfe\xff", b"\xc0\x80", b"\xed\xa0\x80", b"\xf4\x90\x80\x80", b"\xe2\x82"]
    )
)
malformed_lines = st.one_of(
    st.binary(max_size=400),
    deep,
    oversized,
    invalid_utf8,
    inserted(st.just(b"\x00")),
    inserted(st.binary(min_size=1, max_size=8)),
    mutated(),
    st.text(alphabet=" \t\r\x0b\x0c", max_size=20).map(str.encode),
    json_values.map(lambda value: json.dumps(value).encode()),
    not_a_command.map(lambda cmd: json.dumps({"cmd": cmd}).encode()),
    json_values.filter(lambda v: not isinstance(v, str)).map(
        lambda value: json.dumps({"cmd": value}).encode()
    ),
    st.builds(
        lambda cmd, key, value: json.dumps({"cmd": cmd, key: value}).encode(),
        st.sampled_from(COMMANDS),
        st.text(max_size=10).filter(lambda key: key != "cmd"),
        json_values,
    ),
    st.builds(
        lambda a, b: f'{{"cmd": "{a}", "cmd": "{b}"}}'.encode(),
        st.sampled_from(COMMANDS),
        st.sampled_from(COMMANDS),
    ),
    st.sampled_from([b"{}", b'{"Cmd": "halt"}', b'{"cmd": "status", "x": NaN}', b"Infinity"]),
).map(lambda line: line.replace(b"\n", b" "))


# ----------------------------------------------------------------------------- the tests


def _assert_refusal(reply: Any, line: bytes) -> None:
    assert isinstance(reply, dict), (line[:80], reply)
    assert reply["ok"] is False, (line[:80], reply)
    assert reply["state"] is None, (line[:80], reply)
    assert isinstance(reply["message"], str) and reply["message"].strip(), (line[:80], reply)
    assert set(reply) == {"ok", "state", "message"}, (line[:80], reply)


@settings(
    max_examples=250,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
@given(line=malformed_lines, terminated=st.booleans())
@example(line=b"[" * 3000, terminated=True)
@example(line=b"[" * 3000, terminated=False)
@example(line=b"", terminated=True)
@example(line=b"\xff" * (MAX_REQUEST_BYTES + 1), terminated=True)
def test_every_malformed_request_gets_a_json_error_and_the_server_keeps_serving(
    daemon: Daemon, line: bytes, terminated: bool
) -> None:
    """A malformed line is refused with a JSON error; the handler and watchdog never see it."""
    assume(not is_valid_request(line))
    state_before = daemon.service.engine.watchdog.overall_state()
    calls_before = len(daemon.calls)
    oversized = len(line) > MAX_REQUEST_BYTES
    if terminated:
        replies = exchange(daemon.path, line + b"\n" + STATUS + b"\n")
        _assert_refusal(replies[0], line)
        if oversized:
            assert len(replies) == 1, "an oversized line ends the connection"
            assert "longer than" in replies[0]["message"]
        else:
            assert len(replies) == 2, replies
            assert replies[1]["ok"] is True, replies[1]
        if line.strip(b" \t\r\n") == b"[" * 3000:
            assert "nested more than" in replies[0]["message"]
    else:
        replies = exchange(daemon.path, line)
        if line:
            assert len(replies) == 1, replies
            _assert_refusal(replies[0], line)
        else:
            assert replies == [], "a connection that sends nothing is not a request"
    after = exchange(daemon.path, STATUS + b"\n")
    assert len(after) == 1 and after[0]["ok"] is True, after
    status_sent = 2 if terminated and not oversized else 1
    assert daemon.calls[calls_before:] == ["status"] * status_sent
    assert daemon.service.engine.watchdog.overall_state() == state_before
    assert daemon.problems == []


def test_valid_commands_still_reach_the_real_handler(daemon: Daemon) -> None:
    """The same server still carries a real halt to the watchdog (the fuzz is not vacuous)."""
    replies = exchange(daemon.path, b'{"cmd": "halt"}\n' + STATUS + b"\n")
    assert replies[0]["ok"] is True and replies[0]["state"] == "HALT", replies
    assert replies[1]["ok"] is True
    assert daemon.calls[-2:] == ["halt", "status"]
    assert daemon.problems == []
