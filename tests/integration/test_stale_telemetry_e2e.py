"""Stale telemetry: a controller that went quiet is a lost link; a receive thread this host
starved is not.

The real ur_rtde receive interface (in `teleop.arms.ur.URDriver`) against a UR controller
simulator child process (real time above everything here, as a controller on its own machine).
Quiet controller: the simulator is stopped with SIGSTOP. Starved receiver: ur_rtde's receive
thread is put at ``SCHED_IDLE`` while two CPU hogs keep both cores busy, so it waits for a CPU
while the controller keeps sending. Loopback address: 127.0.0.143.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from teleop.arms.ur import URDriver
from teleop.errors import ArmConnectionError
from teleop.sim.processes import SimProcess

pytestmark = pytest.mark.integration

HOST = "127.0.0.143"
STALE_S = 0.1  # the shipped arms.*.telemetry_stale_s


@pytest.fixture()
def driver(tmp_path: Path) -> Iterator[tuple[URDriver, SimProcess]]:
    sim = SimProcess(["ur", "--host", HOST], stderr_path=tmp_path / "ur.log", name="ur").start()
    arm = URDriver("left", HOST, watchdog_min_hz=0.0, stale_after_s=STALE_S)
    try:
        arm.connect(control=False)
        yield arm, sim
    finally:
        if sim.proc is not None and sim.proc.poll() is None:
            os.kill(sim.pid, signal.SIGCONT)
        arm.disconnect()
        sim.stop()


def _poll(arm: URDriver, seconds: float) -> tuple[int, ArmConnectionError | None, float]:
    """Read telemetry every 4 ms for ``seconds`` (or until it raises): readings and error."""
    start = time.monotonic()
    readings = 0
    while time.monotonic() - start < seconds:
        try:
            arm.read_telemetry()
        except ArmConnectionError as exc:
            return readings, exc, time.monotonic() - start
        readings += 1
        time.sleep(0.004)
    return readings, None, seconds


def test_a_quiet_controller_is_a_lost_link_naming_the_controller(
    driver: tuple[URDriver, SimProcess],
) -> None:
    arm, sim = driver
    assert _poll(arm, 0.3)[1] is None  # a live controller: no error
    os.kill(sim.pid, signal.SIGSTOP)
    _, error, after_s = _poll(arm, 3.0)
    assert error is not None, "a stopped controller was never declared lost"
    assert "the controller went quiet" in str(error), error
    # Detected once the silence not explained by this host's own scheduling exceeds 0.1 s
    # (counted from the last timestamp change, before the stop); a busy machine can stretch
    # that, never beyond the starvation limit (2 s).
    assert after_s < 2.5, after_s


def test_a_starved_receive_thread_is_not_a_lost_link(
    driver: tuple[URDriver, SimProcess],
) -> None:
    arm, _sim = driver
    idle = getattr(os, "SCHED_IDLE", None)
    if idle is None or not arm._receiver_tids:
        pytest.skip("needs Linux SCHED_IDLE and ur_rtde's receive thread ids")
    assert _poll(arm, 0.3)[1] is None
    for tid in arm._receiver_tids:
        os.sched_setscheduler(tid, idle, os.sched_param(0))
    hogs = [
        subprocess.Popen(
            [sys.executable, "-c", "import time\nt=time.time()\nwhile time.time()-t<1.2: pass"]
        )
        for _ in range(os.cpu_count() or 2)
    ]
    try:
        readings, error, _ = _poll(arm, 1.0)
        stale_seen = arm._starved_reported
    finally:
        for hog in hogs:
            hog.wait(10)
        for tid in arm._receiver_tids:
            os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
    assert error is None, f"this host's starvation was taken for a lost link: {error}"
    assert readings > 10
    # The scenario really starved it (else this test proves nothing): the timestamp stalled
    # past the staleness limit and the driver said why it did not call it a lost link.
    assert stale_seen, "the receive thread was never starved past 0.1 s (hogs too weak?)"
    assert _poll(arm, 0.3)[1] is None  # and telemetry flows again
