"""A probe for stalls of the machine itself, run beside each pipeline scenario.

``python -m bench.stall_probe OUT [--period-ms 5] [--priority 50]`` sleeps ``period`` in a
loop at SCHED_FIFO ``priority`` (above the daemon's real-time threads, so they cannot delay
it) and notes every wake-up that came more than 2 ms late. On SIGTERM or SIGINT it writes
``{"priority": P, "stalls": [[t_ns, late_ns], ...]}`` (``time.monotonic_ns`` of the wake-up)
to OUT and exits. A late wake-up at that priority is the kernel or the hypervisor, not the
daemon: it tells a latency outlier the machine caused from one the daemon caused.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from pathlib import Path
from types import FrameType

LATE_NS = 2_000_000


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.stall_probe")
    parser.add_argument("out", type=Path)
    parser.add_argument("--period-ms", type=float, default=5.0)
    parser.add_argument("--priority", type=int, default=50)
    args = parser.parse_args(argv)
    priority = 0
    if args.priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.priority))
            priority = args.priority
        except (PermissionError, OSError):
            priority = 0  # no permission: a normal-priority probe still sees gross stalls
    stalls: list[list[int]] = []
    running = True

    def stop(_signum: int, _frame: FrameType | None) -> None:
        nonlocal running
        running = False

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    period_ns = round(args.period_ms * 1e6)
    print("ready", flush=True)
    due = time.monotonic_ns() + period_ns
    while running:
        time.sleep(max(0, due - time.monotonic_ns()) / 1e9)
        now = time.monotonic_ns()
        if now - due > LATE_NS:
            stalls.append([now, now - due])
        due = max(due + period_ns, now)
    args.out.write_text(json.dumps({"priority": priority, "stalls": stalls}), encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
