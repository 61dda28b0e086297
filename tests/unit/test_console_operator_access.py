"""Operator access: the control socket in the runtime directory, group-accessible (0660 and
``control.socket_group``) so an operator in that group can `teleop halt` without flags.

The group tests run a real client as another user (uid 65534, with or without the socket's
group as a supplementary group) against a real `ControlServer`; they need root to do that.
"""

from __future__ import annotations

import asyncio
import grp
import json
import os
import stat
import subprocess
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from teleop import control
from teleop.control import ControlError, ControlServer, default_socket_path, runtime_directory
from teleop.errors import ConfigError
from teleop.settings import settings_from_dict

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


@pytest.fixture
def sock_dir() -> Iterator[Path]:
    with tempfile.TemporaryDirectory(prefix="tacc-", dir="/tmp") as tmp:
        os.chmod(tmp, 0o755)  # the other user must reach the socket file
        yield Path(tmp)


def test_the_runtime_directory_order(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """$RUNTIME_DIRECTORY (systemd) first, then /run/teleop, then $XDG_RUNTIME_DIR, else the
    /tmp fallback."""
    systemd = tmp_path / "systemd"
    system = tmp_path / "run-teleop"
    xdg = tmp_path / "xdg"
    for d in (systemd, system, xdg):
        d.mkdir()
    monkeypatch.setattr(control, "SYSTEM_RUNTIME_DIR", system)
    monkeypatch.setenv("RUNTIME_DIRECTORY", f"{systemd}:{tmp_path / 'second'}")
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(xdg))
    assert runtime_directory() == systemd
    assert default_socket_path() == systemd / "teleop.sock"
    monkeypatch.delenv("RUNTIME_DIRECTORY")
    assert default_socket_path() == system / "teleop.sock"
    system.rmdir()
    assert default_socket_path() == xdg / "teleop.sock"
    monkeypatch.delenv("XDG_RUNTIME_DIR")
    assert runtime_directory() is None
    assert default_socket_path() == Path(f"/tmp/teleop-{os.getuid()}.sock")


def test_socket_group_settings_are_validated() -> None:
    """A bad group name, or a group with mode 0600, is refused naming the key."""
    for bad, why in (
        ({"socket_group": "-rf"}, "expected a group name"),
        ({"socket_group": "operators", "socket_mode": "0600"}, "the group would get no access"),
        ({"socket_mode": "0666"}, "socket_mode"),
    ):
        with pytest.raises(ConfigError, match=why):
            settings_from_dict({"control": bad})
    settings = settings_from_dict({"control": {"socket_group": "operator"}})
    assert settings.control.socket_mode == "0660"


def _run_as_nobody(path: Path, groups: list[int]) -> str:
    result = subprocess.run(
        [os.fspath(SYSTEM_PYTHON), "-I", "-c", CLIENT, os.fspath(path)],
        user=NOBODY,
        group=NOBODY,
        extra_groups=groups,
        capture_output=True,
        text=True,
        timeout=20,
        check=True,
        cwd="/",
    )
    return result.stdout.strip()


needs_root = pytest.mark.skipif(os.geteuid() != 0, reason="needs root to run another user")
needs_python = pytest.mark.skipif(not SYSTEM_PYTHON.exists(), reason="needs /usr/bin/python3")


@needs_root
@needs_python
def test_a_member_of_the_socket_group_may_command_the_daemon(sock_dir: Path) -> None:
    """With mode 0660 and socket_group, another user in that group can halt (the socket is
    0660 and of that group); one outside it is refused by the mode and, were the mode
    loosened, by the peer check."""
    group = grp.getgrnam("operator")
    path = sock_dir / "teleop.sock"
    calls: list[str] = []

    def handler(cmd: str) -> dict[str, Any]:
        calls.append(cmd)
        return {"ok": True, "state": "HALT", "message": "halted"}

    async def main() -> tuple[os.stat_result, str, str, str]:
        server = ControlServer(path, handler, mode=0o660, group="operator")
        await server.start()
        try:
            info = os.stat(path)
            member = await asyncio.to_thread(_run_as_nobody, path, [group.gr_gid])
            outsider = await asyncio.to_thread(_run_as_nobody, path, [])
            os.chmod(path, 0o666)  # an administrator loosened the mode
            loosened = await asyncio.to_thread(_run_as_nobody, path, [])
            return info, member, outsider, loosened
        finally:
            await server.close()

    info, member, outsider, loosened = asyncio.run(main())
    assert stat.S_IMODE(info.st_mode) == 0o660 and info.st_gid == group.gr_gid
    assert json.loads(member)["ok"] is True
    assert outsider == "EACCES"
    refused = json.loads(loosened)
    assert (
        refused["ok"] is False
        and "neither the daemon's user nor in the socket's group" in (refused["message"])
    )
    assert calls == ["halt"], "only the member's halt reached the daemon"


def test_an_unknown_socket_group_is_a_clear_error(sock_dir: Path) -> None:
    """A socket_group that does not exist on this machine stops the start, naming it."""

    async def main() -> None:
        server = ControlServer(sock_dir / "teleop.sock", lambda cmd: {}, group="no-such-grp")
        await server.start()

    with pytest.raises(ControlError, match="socket_group = 'no-such-grp': no such group"):
        asyncio.run(main())
    assert not (sock_dir / "teleop.sock").exists()
