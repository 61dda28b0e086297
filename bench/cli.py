"""Benchmark: how long the operator's commands take to start, as a shell runs them.

``teleop --help``, ``teleop status`` and ``teleop halt`` (both against a control socket path
where no daemon listens, so they stop at "no teleop daemon is running": what is timed is the
start-up, not a daemon's answer) and, for comparison, ``teleop check-config`` on the shipped
settings.toml (which needs pydantic). Each is run as the installed console script's Python
would run it (``python -m teleop ...``) in a fresh process, wall time from spawn to exit, the
median of N runs after one warm-up (the page cache then holds the files). The first three
import none of pydantic, numpy, websockets or structlog (tests/unit/test_cli_imports.py).

Goal: ``--help``, ``status`` and ``halt`` each start within 0.3 s (median) on this 2-core
machine. Run: ``python -m bench.cli`` (``--quick``: 5 runs each instead of 15).
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.common import Row, progress, row

GOAL_S = 0.3
REPO = Path(__file__).resolve().parents[1]


def _commands(socket_path: str) -> list[tuple[str, list[str], bool]]:
    """(label, arguments, judged against the goal)."""
    return [
        ("teleop --help", ["--help"], True),
        ("teleop status (no daemon)", ["status", "--socket", socket_path], True),
        ("teleop halt (no daemon)", ["halt", "--socket", socket_path], True),
        ("teleop check-config settings.toml", ["check-config", str(REPO / "settings.toml")], False),
    ]


def time_command(args: list[str], runs: int) -> list[float]:
    """Wall times (s) of ``runs`` fresh ``python -m teleop ARGS`` processes, after a warm-up."""
    times: list[float] = []
    for i in range(runs + 1):
        start = time.perf_counter()
        subprocess.run(
            [sys.executable, "-m", "teleop", *args],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            timeout=60,
            check=False,
        )
        if i:  # the first run warms the page cache
            times.append(time.perf_counter() - start)
    return times


def run(quick: bool) -> list[Row]:
    runs = 5 if quick else 15
    rows: list[Row] = []
    with tempfile.TemporaryDirectory() as tmp:
        socket_path = str(Path(tmp) / "nobody.sock")
        for label, args, judged in _commands(socket_path):
            progress(f"cli: {label} x{runs}")
            median = statistics.median(time_command(args, runs))
            goal = GOAL_S if judged else None
            rows.append(row(f"start-up {label}, median", median, "s", le=goal))
    return rows


def main() -> None:
    for r in run("--quick" in sys.argv[1:]):
        print(f"{r['name']:52s} {r['value']!s:>8} {r['unit']:2s} {r['goal']}")


if __name__ == "__main__":
    main()
