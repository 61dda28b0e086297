"""The console's per-start token and the 0600 file that keeps it (as Jupyter keeps its own).

At each start the daemon draws a new token (`secrets.token_urlsafe`, 256 bits) and writes
``{"url": ..., "token": ..., "pid": ...}`` to `token_path` next to the control socket, in the
runtime directory (``/run/teleop/teleop.token``, ``$XDG_RUNTIME_DIR/teleop.token``, ...).
The file is created under a random name with ``O_EXCL | O_NOFOLLOW`` and mode 0600, then
renamed into place, so it is never readable by others, not even for a moment, and a link
planted in a shared directory is replaced rather than followed (in a sticky directory such as
/tmp, a file of another user cannot be replaced at all: that start fails with the reason).
`remove_token_file` deletes it at stop if it is still ours.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
from pathlib import Path
from typing import Any

from teleop.errors import TeleopError


class TokenFileError(TeleopError):
    """The token file cannot be written; the message says where and why."""


def new_token() -> str:
    """A fresh token: 43 URL-safe characters, 256 bits of entropy."""
    return secrets.token_urlsafe(32)


def token_path(control_socket: str | os.PathLike[str]) -> Path:
    """Where the token of the daemon with this control socket is kept: ``<socket>.token``
    with the socket's suffix replaced (``teleop.sock`` -> ``teleop.token``)."""
    path = Path(control_socket)
    return path.with_name(path.stem + ".token")


def write_token_file(path: Path, content: dict[str, Any]) -> tuple[int, int]:
    """Write ``content`` as JSON to ``path`` with mode 0600 (atomically); returns the file's
    (device, inode), for `remove_token_file`."""
    data = (json.dumps(content, indent=1) + "\n").encode("utf-8")
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}")
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(tmp, flags, 0o600)
    except OSError as exc:
        raise TokenFileError(f"cannot write the console token file {str(path)!r}: {exc}") from exc
    try:
        with os.fdopen(fd, "wb") as file:
            os.fchmod(file.fileno(), 0o600)  # whatever the umask
            file.write(data)
            file.flush()
        os.replace(tmp, path)
        info = os.stat(path, follow_symlinks=False)
    except OSError as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise TokenFileError(f"cannot write the console token file {str(path)!r}: {exc}") from exc
    return info.st_dev, info.st_ino


def read_token_file(path: Path) -> dict[str, Any] | None:
    """The token file's content, or None when it is missing, unreadable or not ours."""
    try:
        text = path.read_text(encoding="utf-8")
        content = json.loads(text)
    except (OSError, ValueError):
        return None
    return content if isinstance(content, dict) else None


def remove_token_file(path: Path, identity: tuple[int, int] | None) -> None:
    """Delete the token file if it is still the one we wrote (same device and inode)."""
    if identity is None:
        return
    try:
        info = os.stat(path, follow_symlinks=False)
    except OSError:
        return
    if (info.st_dev, info.st_ino) == identity:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(path)
