"""Grippers: a Robotiq gripper through the URCap socket, or one driven by a tool digital output.

Both satisfy ``teleop.arms.base.Gripper``. Calls are synchronous and bounded: every socket
operation has a timeout and every wait for motion has a deadline; failures raise
``GripperError`` with a message that names the host and what went wrong. They are called off
the servo thread.
"""

from __future__ import annotations

import logging
import socket
import time
from typing import Any

from teleop.errors import GripperError

log = logging.getLogger("teleop.arms.grippers")

ROBOTIQ_PORT = 63352


class RobotiqGripper:
    """Robotiq Hand-E / 2F gripper via the Robotiq URCap's ASCII socket (port 63352).

    ``speed`` and ``force`` are 0..255. ``io_timeout_s`` bounds each request/reply,
    ``motion_timeout_s`` how long open/close/activate wait for the gripper to finish.
    ``object_detected()`` is True when the last close stopped on an object (``OBJ 2``).
    """

    def __init__(
        self,
        host: str,
        port: int = ROBOTIQ_PORT,
        *,
        speed: int = 255,
        force: int = 100,
        io_timeout_s: float = 1.0,
        motion_timeout_s: float = 3.0,
        poll_s: float = 0.01,
    ) -> None:
        for label, value in (("speed", speed), ("force", force)):
            if not (0 <= value <= 255):
                raise ValueError(f"{label} must be in 0..255, got {value}")
        if io_timeout_s <= 0 or motion_timeout_s <= 0 or poll_s <= 0:
            raise ValueError("timeouts and poll interval must be positive")
        self.host = host
        self.port = port
        self.speed = speed
        self.force = force
        self.io_timeout_s = io_timeout_s
        self.motion_timeout_s = motion_timeout_s
        self.poll_s = poll_s
        self._sock: socket.socket | None = None
        self._buffer = b""
        self._object = False

    # ------------------------------------------------------------------ link
    def _link(self) -> socket.socket:
        if self._sock is None:
            try:
                sock = socket.create_connection((self.host, self.port), timeout=self.io_timeout_s)
            except OSError as exc:
                raise GripperError(
                    f"gripper at {self.host}:{self.port} unreachable: {exc}"
                ) from exc
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            sock.settimeout(self.io_timeout_s)
            self._sock = sock
            self._buffer = b""
        return self._sock

    def _fail(self, message: str, exc: BaseException | None = None) -> GripperError:
        self.disconnect()
        error = GripperError(f"gripper at {self.host}:{self.port}: {message}")
        if exc is not None:
            error.__cause__ = exc
        return error

    def _read_until(self, predicate: Any, what: str) -> bytes:
        sock = self._link()
        deadline = time.monotonic() + self.io_timeout_s
        while True:
            found = predicate(self._buffer)
            if found is not None:
                reply: bytes = self._buffer[:found]
                self._buffer = self._buffer[found:]
                return reply
            if time.monotonic() > deadline:
                raise self._fail(f"no reply to {what} within {self.io_timeout_s} s")
            try:
                chunk = sock.recv(1024)
            except OSError as exc:
                raise self._fail(f"no reply to {what}: {exc}", exc) from exc
            if not chunk:
                raise self._fail(f"connection closed while waiting for the reply to {what}")
            self._buffer += chunk

    def _send(self, line: str) -> None:
        sock = self._link()
        try:
            sock.sendall((line + "\n").encode("ascii"))
        except OSError as exc:
            raise self._fail(f"cannot send {line!r}: {exc}", exc) from exc

    def _set(self, **values: int) -> None:
        line = "SET " + " ".join(f"{name} {value}" for name, value in values.items())
        self._send(line)

        def ack(buffer: bytes) -> int | None:
            stripped = buffer.lstrip(b"\r\n")
            skipped = len(buffer) - len(stripped)
            if stripped.startswith(b"ack"):
                return skipped + 3
            if len(stripped) >= 3 or b"\n" in stripped:
                raise self._fail(f"unexpected reply {buffer!r} to {line!r}")
            return None

        self._read_until(ack, line)

    def _get(self, name: str) -> int:
        line = f"GET {name}"
        self._send(line)

        def newline(buffer: bytes) -> int | None:
            index = buffer.find(b"\n")
            return None if index < 0 else index + 1

        reply = self._read_until(newline, line).decode("ascii", "replace").strip()
        words = reply.split()
        if len(words) != 2 or words[0] != name or not words[1].lstrip("-").isdigit():
            raise self._fail(f"unexpected reply {reply!r} to {line!r}")
        return int(words[1])

    # ------------------------------------------------------------------ Gripper
    def activate(self) -> None:
        """Activate (STA 3) if not active yet; waits at most ``motion_timeout_s``."""
        if self._get("STA") == 3:
            return
        self._set(ACT=1)
        deadline = time.monotonic() + self.motion_timeout_s
        while self._get("STA") != 3:
            if time.monotonic() > deadline:
                raise self._fail(f"not active {self.motion_timeout_s} s after SET ACT 1")
            time.sleep(self.poll_s)

    def _move(self, position: int) -> int:
        if self._get("STA") != 3:
            self.activate()
        self._set(POS=position, SPE=self.speed, FOR=self.force, GTO=1)
        deadline = time.monotonic() + self.motion_timeout_s
        while True:
            obj = self._get("OBJ")
            if obj != 0:
                return obj
            if time.monotonic() > deadline:
                raise self._fail(f"still moving {self.motion_timeout_s} s after POS {position}")
            time.sleep(self.poll_s)

    def open(self) -> None:
        """Open fully and wait until the fingers stop."""
        self._move(0)

    def close(self) -> None:
        """Close until an object or the end stop; remembers whether it hit an object."""
        obj = self._move(255)
        self._object = obj == 2

    def object_detected(self) -> bool:
        """True when the last close stopped on an object."""
        return self._object

    def disconnect(self) -> None:
        """Close the socket. Idempotent; never raises."""
        sock, self._sock = self._sock, None
        self._buffer = b""
        if sock is not None:
            try:
                sock.close()
            except OSError:
                pass


class ToolDigitalOutputGripper:
    """A pneumatic or electric gripper wired to a tool digital output (RTDEIOInterface).

    ``output`` is the tool output (0 or 1); ``close_level`` the level that closes it. There
    is no feedback: ``object_detected()`` is always False, and open/close return once the
    controller accepted the output change (plus ``actuation_s`` if given).
    """

    def __init__(
        self,
        host: str,
        output: int = 0,
        *,
        close_level: bool = True,
        actuation_s: float = 0.0,
    ) -> None:
        if output not in (0, 1):
            raise ValueError(f"tool digital output must be 0 or 1, got {output}")
        if actuation_s < 0:
            raise ValueError(f"actuation_s must be >= 0, got {actuation_s}")
        self.host = host
        self.output = output
        self.close_level = close_level
        self.actuation_s = actuation_s
        self._io: Any = None
        self._connected = False

    def activate(self) -> None:
        """Open the RTDE IO link (the gripper itself needs no activation).

        The ur_rtde object is created once and reused through ``reconnect()`` (destroying it
        holds the GIL for ~0.5 s).
        """
        if self._connected:
            return
        import rtde_io

        try:
            if self._io is None:
                self._io = rtde_io.RTDEIOInterface(self.host)
            elif not self._io.reconnect():
                raise GripperError(f"tool-output gripper: cannot reach {self.host}")
        except RuntimeError as exc:
            raise GripperError(f"tool-output gripper: cannot reach {self.host}: {exc}") from exc
        self._connected = True

    def _set(self, level: bool) -> None:
        self.activate()
        try:
            ok = self._io.setToolDigitalOut(self.output, level)
        except RuntimeError as exc:
            self.disconnect()
            raise GripperError(f"tool-output gripper at {self.host}: {exc}") from exc
        if not ok:
            raise GripperError(
                f"tool-output gripper at {self.host}: setToolDigitalOut({self.output}, {level}) "
                "was refused"
            )
        if self.actuation_s:
            time.sleep(self.actuation_s)

    def open(self) -> None:
        """Drive the output to the open level."""
        self._set(not self.close_level)

    def close(self) -> None:
        """Drive the output to the close level."""
        self._set(self.close_level)

    def object_detected(self) -> bool:
        """Always False: a plain digital output gives no feedback."""
        return False

    def disconnect(self) -> None:
        """Close the RTDE IO link. Idempotent; never raises."""
        if not self._connected:
            return
        self._connected = False
        io = self._io
        if io is not None:
            try:
                io.disconnect()
            except Exception as exc:  # noqa: BLE001 - the stop path must never raise
                log.debug("gripper.disconnect_error_ignored", extra={"error": repr(exc)})
