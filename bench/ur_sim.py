"""Benchmark: what one UR controller simulator costs the host, per control cycle.

The simulator stands in for a controller that has a machine of its own, but in simulation it
shares the daemon's host and runs above it (SCHED_FIFO 30), so every microsecond it spends is
taken from the daemon, the tracking service and the tests. Measured here: the CPU time of its
500 Hz cycle thread (``time.thread_time`` around the whole loop, so the wake-ups and the
sends are included), per cycle and as a share of one core, in four situations, each with the
real ur_rtde in a child process (the client holds the GIL in its native calls, so it cannot
share the simulator's interpreter):

* ``none``: no client connected;
* ``receive``: an ``RTDEReceiveInterface`` (ur_rtde's default output recipe at 500 Hz);
* ``hold``: receive plus ``RTDEControlInterface`` streaming servoL to the same pose at 500 Hz;
* ``move``: the same, the pose on a 20 mm sinusoid.

Goal: a moving arm costs at most 30 % of a core (two arms then leave the 2-core machine
more than one core for everything else). Run: ``python -m bench.ur_sim`` (``--quick``: 2 s
per situation instead of 5).
"""

from __future__ import annotations

import subprocess
import sys
import time
from typing import Any

from bench.common import Row, progress, row
from teleop.sim.ur.server import ControllerSimulator

HOST = "127.0.0.71"
GOAL_MOVE_PERCENT = 30.0
SITUATIONS = ("none", "receive", "hold", "move")

_CLIENT = """
import math, sys, time
host, mode, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3])
if mode == "none":
    time.sleep(seconds)
    sys.exit()
import rtde_control, rtde_receive
receive = rtde_receive.RTDEReceiveInterface(host)
control = None if mode == "receive" else rtde_control.RTDEControlInterface(host)
home = list(receive.getActualTCPPose())
start, k = time.monotonic(), 0
while time.monotonic() - start < seconds:
    k += 1
    if control is None:
        time.sleep(0.01)
        continue
    t = control.initPeriod()
    pose = list(home)
    pose[0] += 0.02 * math.sin(k * 0.004) * (mode == "move")
    control.servoL(pose, 0.25, 1.0, 0.002, 0.1, 300)
    control.waitPeriod(t)
if control is not None:
    control.servoStop()
    control.stopScript()
    control.disconnect()
receive.disconnect()
"""


class _MeasuredSimulator(ControllerSimulator):
    """The simulator with its cycle thread's CPU time taken around the whole loop."""

    cpu_s = 0.0
    measured_cycles = 0

    def _cycle_loop(self) -> None:
        start_cpu, start_cycles = time.thread_time(), self.cycles
        try:
            super()._cycle_loop()
        finally:
            self.cpu_s = time.thread_time() - start_cpu
            self.measured_cycles = self.cycles - start_cycles


def measure(situation: str, seconds: float) -> dict[str, Any]:
    """One situation: cycle-thread CPU per cycle (µs) and as a share of a core (%)."""
    sim = _MeasuredSimulator(HOST)
    sim.start()
    began = time.monotonic()
    try:
        subprocess.run(
            [sys.executable, "-c", _CLIENT, HOST, situation, str(seconds)],
            check=True,
            timeout=seconds + 30.0,
        )
    finally:
        sim.stop()
    wall = time.monotonic() - began
    cycles = max(sim.measured_cycles, 1)
    return {
        "us_per_cycle": sim.cpu_s / cycles * 1e6,
        "percent": sim.cpu_s / wall * 100.0,
        "cycles": sim.measured_cycles,
        "lateness_p99_us": sim.cycle_stats()["lateness_p99_us"],
    }


def run(quick: bool) -> list[Row]:
    seconds = 2.0 if quick else 5.0
    rows: list[Row] = []
    for situation in SITUATIONS:
        progress(f"ur_sim: {situation} ({seconds:g} s)")
        m = measure(situation, seconds)
        goal = GOAL_MOVE_PERCENT if situation == "move" else None
        rows.append(row(f"ur_sim {situation}: cycle CPU", m["us_per_cycle"], "us", digits=1))
        rows.append(row(f"ur_sim {situation}: share of a core", m["percent"], "%", le=goal))
    return rows


def main() -> None:
    for r in run("--quick" in sys.argv[1:]):
        print(f"{r['name']:40s} {r['value']!s:>10} {r['unit']:4s} {r['goal']}")


if __name__ == "__main__":
    main()
