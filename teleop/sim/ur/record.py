"""The simulator's ``--record`` file: JSON lines, one command or event per line.

Command lines (every servo, move, stop or other non-zero command the control script receives)::

    {"kind": "command", "t_ns": 123, "effective_ns": 123, "cmd": "servoL", "id": 24,
     "pose": [...], "args": {...}, "tcp": [...], "q": [...]}

``t_ns`` is ``time.monotonic_ns()`` when the RTDE package arrived, ``effective_ns`` when it
takes effect (``t_ns`` + ``--latency-ms``), ``pose`` the commanded pose (servoL, moveL,
moveJ_IK) or ``joints`` the commanded joints (servoJ, moveJ, moveL_FK), ``tcp`` the reported
actual TCP pose (with ``--tcp-offset-mm``) and ``q`` the actual joints at arrival.

Event lines: ``{"kind": "event", "t_ns": ..., "event": "watchdog", ...}`` for program start and
stop, watchdog expiry (with ``last_update_ns``, the arrival time of the last package that
updated the watched register), protective stops and releases, IK failures and connections.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path
from typing import IO


class Recorder:
    """Thread-safe JSON-lines writer; flushes at most every ``flush_s`` and on close."""

    def __init__(self, path: str | Path, flush_s: float = 0.1) -> None:
        self._file: IO[str] | None = open(path, "w", encoding="utf-8")  # noqa: SIM115
        self._lock = threading.Lock()
        self._flush_s = flush_s
        self._last_flush = time.monotonic()
        self.lines = 0

    def write(self, record: dict[str, object]) -> None:
        """Append one record (dropped silently after close)."""
        text = json.dumps(record, separators=(",", ":")) + "\n"
        with self._lock:
            if self._file is None:
                return
            self._file.write(text)
            self.lines += 1

    def maybe_flush(self) -> None:
        """Flush when the last flush is older than ``flush_s``."""
        now = time.monotonic()
        if now - self._last_flush < self._flush_s:
            return
        self._last_flush = now
        with self._lock:
            if self._file is not None:
                self._file.flush()

    def close(self) -> None:
        """Flush and close. Idempotent."""
        with self._lock:
            if self._file is not None:
                self._file.flush()
                self._file.close()
                self._file = None
