"""The logging pipeline (teleop.logs): rounding, paths, stdlib routing, native output capture.

The fd-level capture is exercised in a child interpreter: it swaps file descriptors 1 and 2,
which in pytest's own process would fight pytest's output capture.
"""

from __future__ import annotations

import io
import json
import logging
import subprocess
import sys
import textwrap
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from teleop.logs import configure_logging, get_logger, reset_logging


@pytest.fixture
def stream() -> Iterator[io.StringIO]:
    """JSON logs into a string buffer; the process's logging is reset afterwards."""
    buf = io.StringIO()
    configure_logging("info", "json", stream=buf)
    try:
        yield buf
    finally:
        reset_logging()


def _lines(buf: io.StringIO) -> list[dict[str, Any]]:
    return [json.loads(line) for line in buf.getvalue().splitlines()]


def test_floats_are_rounded_to_their_precision_and_paths_are_strings(
    stream: io.StringIO,
) -> None:
    """Floats keep 3 decimals (3 significant digits below 0.1), nested too; paths are str."""
    get_logger("t").info(
        "test.numbers",
        duration_s=2.1459997399999997,
        tiny=0.000123456,
        whole=3.0,
        count=7,
        nested={"pose": [0.123456, -1.0000004], "dir": Path("/tmp/x")},
        path=Path("/tmp/teleop-0.sock"),
    )
    (entry,) = _lines(stream)
    assert entry["duration_s"] == 2.146
    assert entry["tiny"] == 0.000123
    assert entry["whole"] == 3.0 and entry["count"] == 7
    assert entry["nested"] == {"pose": [0.123, -1.0], "dir": "/tmp/x"}
    assert entry["path"] == "/tmp/teleop-0.sock"
    assert "PosixPath" not in stream.getvalue()


def test_stdlib_records_under_teleop_render_as_json_with_level_and_extra(
    stream: io.StringIO,
) -> None:
    """A stdlib logger under ``teleop`` goes through the same renderer, with its extra fields."""
    log = logging.getLogger("teleop.arms.ur")
    log.warning("arm.telemetry_starved", extra={"arm": "left", "waited_s": 0.12345})
    log.debug("arm.disconnect_error_ignored", extra={"error": "x"})  # below the level
    log.info("old style %s", "args")
    first, second = _lines(stream)
    assert first["event"] == "arm.telemetry_starved" and first["level"] == "warning"
    assert first["component"] == "teleop.arms.ur"
    assert first["arm"] == "left" and first["waited_s"] == 0.123
    assert "timestamp" in first
    assert second["event"] == "old style args" and second["level"] == "info"


def test_configuring_again_replaces_the_handler(stream: io.StringIO) -> None:
    """A second configure_logging call does not duplicate stdlib lines; the last stream wins."""
    other = io.StringIO()
    configure_logging("info", "json", stream=other)
    logging.getLogger("teleop.control").info("control.listening", extra={"path": "/x"})
    get_logger("t").warning("test.after")
    assert stream.getvalue() == ""
    events = [(e["event"], e["level"]) for e in _lines(other)]
    assert events == [("control.listening", "info"), ("test.after", "warning")]


_CHILD = textwrap.dedent(
    """
    import ctypes, sys, time
    from teleop.logs import capture_native_output, configure_logging
    configure_logging("info", "json")
    libc = ctypes.CDLL(None)
    with capture_native_output():
        libc.perror(b"connect")           # C stderr, unbuffered (as ur_rtde's connect errors)
        libc.puts(b"RTDE native line")    # C stdout
        print("python stdout line", flush=True)
        print("python stderr line", file=sys.stderr, flush=True)
        time.sleep(0.05)
    libc.perror(b"after")                 # the descriptors are back
    """
)


def test_native_output_on_fds_1_and_2_becomes_warning_events() -> None:
    """Inside capture_native_output, what native code writes to fd 1/2 comes out as
    ``ur_rtde.output`` JSON lines at warning; Python's own prints pass unchanged."""
    result = subprocess.run(
        [sys.executable, "-c", _CHILD],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    out_lines = result.stdout.splitlines()
    assert "python stdout line" in out_lines
    events = [json.loads(line) for line in out_lines if line.startswith("{")]
    native = {(e["fd"], e["line"].split(":")[0]) for e in events}
    assert native == {("stderr", "connect"), ("stdout", "RTDE native line")}, events
    assert all(e["event"] == "ur_rtde.output" and e["level"] == "warning" for e in events)
    err_lines = result.stderr.splitlines()
    assert "python stderr line" in err_lines
    assert not any(line.startswith("connect") for line in err_lines), err_lines
    assert any(line.startswith("after") for line in err_lines), err_lines
