"""Stale telemetry: a controller that went quiet is a lost link; a receive thread this host
starved is not.

The real ur_rtde receive interface (in `teleop.arms.ur.URDriver`) against a UR controller
simulator child process (real time above everything here, as a controller on its own machine).
Quiet controller: the simulator is stopped with SIGSTOP. Starved receiver: ur_rtde's receive
threads are pinned to CPU 0 under a SCHED_FIFO busy loop pinned there too (what a real-time
writer on a busy host does to a normal-priority thread), so they wait for a CPU while the
controller keeps sending; the test's own thread reads from CPU 1. Loopback address: 127.0.0.143.
"""

from __future__ import annotations

import logging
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


# A real-time busy loop on CPU 0 for 1.2 s. The kernel's real-time throttling may still give
# normal threads there up to 5 % of each second; the starvation is far past 0.1 s either way.
_FIFO_HOG = """
import os, time
os.sched_setaffinity(0, {0})
os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
t = time.monotonic()
while time.monotonic() - t < 1.2:
    pass
"""


def test_a_starved_receive_thread_is_not_a_lost_link(
    driver: tuple[URDriver, SimProcess], caplog: pytest.LogCaptureFixture
) -> None:
    arm, _sim = driver
    if (
        not arm._receiver_tids
        or len(os.sched_getaffinity(0)) < 2
        or 1 not in os.sched_getaffinity(0)
    ):
        pytest.skip("needs CPUs 0 and 1 and ur_rtde's receive thread ids")
    assert _poll(arm, 0.3)[1] is None
    own_cpus = os.sched_getaffinity(0)
    try:
        for tid in arm._receiver_tids:
            os.sched_setaffinity(tid, {0})
        os.sched_setaffinity(0, {1})  # this (the reading) thread only
        hog = subprocess.Popen([sys.executable, "-c", _FIFO_HOG], stderr=subprocess.PIPE)
        try:
            time.sleep(0.05)
            if hog.poll() is not None:
                reason = hog.stderr.read().decode() if hog.stderr else ""
                pytest.skip(f"cannot run a SCHED_FIFO hog here: {reason!r}")
            with caplog.at_level(logging.WARNING, logger="teleop.arms.ur"):
                readings, error, _ = _poll(arm, 1.0)
        finally:
            hog.wait(10)
            if hog.stderr is not None:
                hog.stderr.close()
    finally:
        os.sched_setaffinity(0, own_cpus)
        for tid in arm._receiver_tids:
            os.sched_setaffinity(tid, own_cpus)
    assert error is None, f"this host's starvation was taken for a lost link: {error}"
    assert readings > 10
    # The scenario really starved it (else this test proves nothing): the timestamp stalled
    # past the staleness limit and the driver said why it did not call it a lost link.
    warned = [r.getMessage() for r in caplog.records if r.getMessage() == "arm.telemetry_starved"]
    assert warned, "the receive thread was never starved past 0.1 s"
    assert _poll(arm, 0.3)[1] is None  # and telemetry flows again
