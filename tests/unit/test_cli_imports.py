"""`teleop --help`, `teleop halt` and `teleop status` start without pydantic, numpy or websockets.

Each command line runs in a fresh interpreter (``python -c``) that imports `teleop.cli`, runs
``main`` and prints the top-level packages it loaded; the heavy ones must not be among them.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

HEAVY = ("pydantic", "numpy", "websockets", "structlog", "asyncio")
REPO = Path(__file__).resolve().parents[2]

PROBE = """
import json, sys
from teleop import cli
try:
    code = cli.main(json.loads(sys.argv[1]))
except SystemExit as exc:
    code = exc.code
print(json.dumps({"code": code, "modules": sorted({m.split(".")[0] for m in sys.modules})}))
"""


def _loaded(args: list[str], cwd: Path) -> tuple[int, set[str]]:
    result = subprocess.run(
        [sys.executable, "-c", PROBE, json.dumps(args)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=cwd,
        check=False,
    )
    report = json.loads(result.stdout.splitlines()[-1])
    return int(report["code"]), set(report["modules"])


@pytest.mark.parametrize(
    ("args", "code"),
    [
        (["--help"], 0),
        (["--version"], 0),
        (["status", "--help"], 0),
        (["status"], 1),  # no daemon: a runtime failure
        (["halt"], 1),
        (["reset", "--socket", "{tmp}/other.sock"], 1),
        (["resume", "--config", "{tmp}/settings.toml"], 1),
    ],
    ids=["help", "version", "status-help", "status", "halt", "reset-socket", "resume-config"],
)
def test_light_commands_import_no_heavy_package(args: list[str], code: int) -> None:
    """The operator commands and the help start light: no pydantic, numpy, websockets, asyncio.

    They run in a directory whose ./settings.toml points the control socket at a path where no
    daemon listens (and has an invalid mapping key, which an operator command ignores).
    """
    with tempfile.TemporaryDirectory(prefix="tcli-", dir="/tmp") as tmp:
        (Path(tmp) / "settings.toml").write_text(
            f'[control]\nsocket = "{tmp}/teleop.sock"\n\n[mapping]\ngain = 99.0\n',
            encoding="utf-8",
        )
        got, modules = _loaded([a.format(tmp=tmp) for a in args], Path(tmp))
    assert got == code
    assert "teleop" in modules
    assert not modules & set(HEAVY), sorted(modules & set(HEAVY))


def test_check_config_still_loads_the_settings_model() -> None:
    """The probe is not vacuous: check-config does load pydantic."""
    code, modules = _loaded(["check-config", "settings.toml"], REPO)
    assert code == 0
    assert "pydantic" in modules
