"""Logging set-up: one structlog pipeline for every line the daemon writes.

JSON lines when the output is not a TTY, console rendering when it is. The daemon logs state
changes and a periodic metrics line, never one line per frame. Event names are stable dotted
names (``safety.transition``, ``arm.link``); docs/logging.md lists them with their levels.

Three sources end in the same renderer:

* structlog loggers (`get_logger`);
* the standard-library loggers under ``teleop`` (``teleop.arms.ur``, ``teleop.control``, the UR
  simulator when it runs in this process): a handler on the ``teleop`` logger formats their
  records through `structlog.stdlib.ProcessorFormatter`, with the record's ``extra`` fields;
* in the daemon only, the native output of ur_rtde's C++ code (``connect: Connection refused``
  and the like) written straight to file descriptors 1 and 2: `capture_native_output` puts
  pipes under those descriptors and re-emits each line as ``ur_rtde.output`` at warning.

Before rendering, floats are rounded to their precision (`round_floats`) and paths become
strings (`paths_to_str`), anywhere in the event, nested lists and dicts included.
"""

from __future__ import annotations

import ctypes
import logging
import math
import os
import sys
import threading
from collections.abc import Iterator, MutableMapping
from contextlib import contextmanager
from pathlib import PurePath
from typing import Any, Literal, TextIO

import structlog

_LEVELS = {
    "debug": logging.DEBUG,
    "info": logging.INFO,
    "warning": logging.WARNING,
    "error": logging.ERROR,
}

# Floats keep 3 decimals (ms to the microsecond, mm to the micrometre, s to the ms); smaller
# magnitudes keep 3 significant digits instead of collapsing to 0.
DECIMALS = 3
SIGNIFICANT = 3

NATIVE_EVENT = "ur_rtde.output"


def _round(value: Any) -> Any:
    if isinstance(value, bool | int | str) or value is None:
        return value
    if isinstance(value, float):
        if not math.isfinite(value) or value == 0.0:
            return value
        if abs(value) >= 10.0 ** (-DECIMALS + SIGNIFICANT - 1):
            return round(value, DECIMALS)
        return float(f"{value:.{SIGNIFICANT}g}")
    if isinstance(value, PurePath):
        return str(value)
    if isinstance(value, dict):
        return {k: _round(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_round(v) for v in value]
    return value


def round_floats(
    _logger: Any, _method: str, event_dict: MutableMapping[str, Any]
) -> MutableMapping[str, Any]:
    """Round every float of the event (nested too) to `DECIMALS` places (`SIGNIFICANT`
    significant digits below 0.1); paths met on the way become strings."""
    for key, value in event_dict.items():
        event_dict[key] = _round(value)
    return event_dict


def paths_to_str(
    _logger: Any, _method: str, event_dict: MutableMapping[str, Any]
) -> MutableMapping[str, Any]:
    """Paths as plain strings, not ``PosixPath('...')`` (top-level values; `round_floats`
    also converts nested ones)."""
    for key, value in event_dict.items():
        if isinstance(value, PurePath):
            event_dict[key] = str(value)
    return event_dict


def _stdlib_component(
    _logger: Any, _method: str, event_dict: MutableMapping[str, Any]
) -> MutableMapping[str, Any]:
    """A standard-library record's logger name as ``component`` (as `get_logger` binds it)."""
    record = event_dict.get("_record")
    if record is not None and "component" not in event_dict:
        event_dict["component"] = record.name
    return event_dict


class _CurrentStream:
    """The stream to write to, looked up at each write: ``sys.stdout`` when none was given, so
    the lines follow `capture_native_output` swapping it for the real terminal or file."""

    def __init__(self, stream: TextIO | None) -> None:
        self._stream = stream

    def get(self) -> TextIO:
        return self._stream if self._stream is not None else sys.stdout


class _StreamLoggerFactory:
    def __init__(self, target: _CurrentStream) -> None:
        self._target = target

    def __call__(self, *args: Any) -> structlog.PrintLogger:
        return structlog.PrintLogger(self._target.get())


class _StdlibHandler(logging.Handler):
    """Writes standard-library records, formatted by structlog, to the current stream."""

    def __init__(self, target: _CurrentStream) -> None:
        super().__init__()
        self._target = target

    def emit(self, record: logging.LogRecord) -> None:
        try:
            line = self.format(record)
            out = self._target.get()
            out.write(line + "\n")
            out.flush()
        except Exception:  # noqa: BLE001 - logging must never raise into the caller
            self.handleError(record)


_handler: _StdlibHandler | None = None


def configure_logging(
    level: str = "info",
    fmt: Literal["auto", "json", "console"] = "auto",
    stream: TextIO | None = None,
) -> None:
    """Configure structlog and the ``teleop`` stdlib loggers for the process; safe to call
    more than once (the last call wins). ``stream`` defaults to ``sys.stdout`` at each write."""
    global _handler
    target = _CurrentStream(stream)
    out = target.get()
    tty = out.isatty()
    use_console = fmt == "console" or (fmt == "auto" and tty)
    renderer: structlog.typing.Processor = (
        structlog.dev.ConsoleRenderer(colors=tty)
        if use_console
        else structlog.processors.JSONRenderer()
    )
    stamper = structlog.processors.TimeStamper(fmt="iso", utc=True)
    threshold = _LEVELS.get(level, logging.INFO)
    structlog.configure(
        processors=[
            structlog.contextvars.merge_contextvars,
            structlog.processors.add_log_level,
            stamper,
            structlog.processors.StackInfoRenderer(),
            structlog.processors.format_exc_info,
            paths_to_str,
            round_floats,
            renderer,
        ],
        wrapper_class=structlog.make_filtering_bound_logger(threshold),
        logger_factory=_StreamLoggerFactory(target),
        cache_logger_on_first_use=False,
    )
    formatter = structlog.stdlib.ProcessorFormatter(
        foreign_pre_chain=[
            structlog.stdlib.add_log_level,
            _stdlib_component,
            structlog.stdlib.ExtraAdder(),
            stamper,
        ],
        processors=[
            structlog.stdlib.ProcessorFormatter.remove_processors_meta,
            structlog.processors.format_exc_info,
            paths_to_str,
            round_floats,
            renderer,
        ],
    )
    teleop_logger = logging.getLogger("teleop")
    if _handler is not None:
        teleop_logger.removeHandler(_handler)
    _handler = _StdlibHandler(target)
    _handler.setFormatter(formatter)
    teleop_logger.addHandler(_handler)
    teleop_logger.setLevel(threshold)


def reset_logging() -> None:
    """Undo `configure_logging`: structlog's defaults, no handler on the ``teleop`` logger."""
    global _handler
    structlog.reset_defaults()
    if _handler is not None:
        logging.getLogger("teleop").removeHandler(_handler)
        _handler = None
    logging.getLogger("teleop").setLevel(logging.NOTSET)


def get_logger(name: str) -> structlog.typing.FilteringBoundLogger:
    """A lazy logger bound to ``component=name``: it follows later `configure_logging` calls."""
    logger: structlog.typing.FilteringBoundLogger = structlog.get_logger(component=name)
    return logger


# ----------------------------------------------------------------- native output (fd level)


def _libc_flush() -> None:
    """Flush C stdio's buffers (ur_rtde's std::cout goes through them)."""
    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):
        pass


def _libc_line_buffered() -> None:
    """C's stdout line-buffered, so a native line reaches the pipe when it ends, not at exit."""
    try:
        libc = ctypes.CDLL(None)
        c_stdout = ctypes.c_void_p.in_dll(libc, "stdout")
        libc.setvbuf(c_stdout, None, 1, 0)  # _IOLBF
    except (OSError, AttributeError, ValueError):
        pass


def _reader(read_fd: int, name: str, passthrough_fd: int) -> None:
    log = get_logger("ur_rtde")
    with open(read_fd, "rb", buffering=0, closefd=True) as pipe:
        pending = b""
        while True:
            chunk = pipe.read(4096)
            if not chunk:
                break
            pending += chunk
            *lines, pending = pending.split(b"\n")
            for raw in lines:
                _emit_native(log, raw, name, passthrough_fd)
        if pending:
            _emit_native(log, pending, name, passthrough_fd)


def _emit_native(
    log: structlog.typing.FilteringBoundLogger, raw: bytes, name: str, passthrough_fd: int
) -> None:
    text = raw.decode("utf-8", "replace").rstrip("\r")
    if not text.strip():
        return
    if NATIVE_EVENT in text:
        # One of our own lines that came back through the pipe (a stream configured on the
        # captured descriptor): pass it through instead of logging it again, forever.
        try:
            os.write(passthrough_fd, raw + b"\n")
        except OSError:  # the block has ended and closed it
            pass
        return
    log.warning(NATIVE_EVENT, line=text, fd=name)


@contextmanager
def capture_native_output() -> Iterator[None]:
    """Put pipes under file descriptors 1 and 2 for the block; a thread per pipe re-emits each
    line written there (by native code: Python's ``sys.stdout``/``sys.stderr`` are pointed at
    the original descriptors meanwhile) as a ``ur_rtde.output`` warning. For the daemon's
    process only (`teleop run`, `teleop demo`); child processes started inside the block
    inherit the pipes."""
    for stream in (sys.stdout, sys.stderr):
        stream.flush()
    _libc_flush()
    saved: dict[int, int] = {}
    threads: list[threading.Thread] = []
    old_streams = (sys.stdout, sys.stderr)
    new_streams: list[TextIO] = []
    try:
        for fd, name in ((1, "stdout"), (2, "stderr")):
            saved[fd] = os.dup(fd)
            read_fd, write_fd = os.pipe()
            os.dup2(write_fd, fd)
            os.close(write_fd)
            thread = threading.Thread(
                target=_reader,
                args=(read_fd, name, saved[fd]),
                name=f"native-{name}",
                daemon=True,  # a child holding the pipe must not hold up the exit
            )
            thread.start()
            threads.append(thread)
        _libc_line_buffered()
        for fd, old in ((1, old_streams[0]), (2, old_streams[1])):
            new = open(  # noqa: SIM115 - closed when the block ends
                os.dup(saved[fd]),
                "w",
                encoding=getattr(old, "encoding", None) or "utf-8",
                errors=getattr(old, "errors", None) or "strict",
                buffering=1,
            )
            new_streams.append(new)
        sys.stdout, sys.stderr = new_streams[0], new_streams[1]
        yield
    finally:
        for stream in new_streams:
            stream.flush()
        _libc_flush()
        sys.stdout, sys.stderr = old_streams
        for fd, original in saved.items():
            os.dup2(original, fd)  # the pipe's last write end goes: its reader sees EOF
        for thread in threads:
            thread.join(timeout=1.0)
        for stream in new_streams:
            stream.close()
        for original in saved.values():
            os.close(original)
