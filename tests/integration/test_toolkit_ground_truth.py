"""Ground truth for the measurement toolkit, against the real pipeline on loopback.

Each test records a real session — the tracking simulator playing a scripted motion, the daemon
(`Service`, ur_rtde backend) and two UR controller simulator processes, one of them (or both)
with a known fault injected — and checks that `teleop.toolkit` (``load_session`` + ``analyze``)
measures the fault back within a stated tolerance:

* controller input latency 40 ms (``--latency-ms 40``) vs none: response time +40 ± 3 ms;
* a constant 4 mm offset of the reported TCP (``--tcp-offset-mm``): positional error 4 ± 0.3 mm;
* 15 ms latency on the right controller only: inter-arm lag 15 ± 2 ms;
* a daemon stopped by SIGTERM leaves a complete file; one killed by SIGKILL leaves a file read
  up to its last chunk and reported as truncated;
* a 20 s session loses no message.

The simulators are the ground truth only while their 500 Hz control loops keep their deadlines:
when a measurement misses its tolerance *and* a simulator reported that it fell behind (an
overloaded shared machine), the test is skipped with both facts in the reason instead of
failing on a ground truth that did not hold (see gt_helpers.SimHealth).
"""

from __future__ import annotations

import signal
import time
from contextlib import ExitStack
from pathlib import Path

import numpy as np
import pytest
from gt_helpers import (
    GroundTruthRun,
    daemon_process,
    gt_settings,
    response_ms,
    run_session,
    stop_process,
    ur_simulators,
    wait_for_session,
    write_settings,
)

from teleop.frames import ARM_NAMES, ArmName
from teleop.sim.processes import SimProcess
from teleop.toolkit.report import analyze, format_report
from teleop.toolkit.session import load_session

pytestmark = [pytest.mark.integration, pytest.mark.timeout(90)]

CHILD_HOSTS: dict[ArmName, str] = {"left": "127.0.0.83", "right": "127.0.0.84"}


def check(ok: bool, message: str, *runs: GroundTruthRun) -> None:
    """Assert ``ok``; but skip when it failed while a simulator did not hold real time."""
    if not ok and not all(run.realtime for run in runs):
        health = " | ".join(run.health_text() for run in runs)
        pytest.skip(f"simulator not real time (machine overloaded: {health}); {message}")
    assert ok, f"{message} ({' | '.join(run.health_text() for run in runs)})"


def test_controller_latency_of_40_ms_raises_response_time_by_40_ms(tmp_path: Path) -> None:
    """40 ms of controller input latency raises the measured response time by 40 ± 3 ms."""
    # The default acceleration limit (2.5 m/s²) makes the TCP take ~30 ms to reach its onset
    # speed, starting from whatever jitter-following motion it had: that spreads single
    # responses by ±10 ms. A high limit leaves the filter and the servo, which repeat exactly,
    # so ~20 onsets per run pin the median to a millisecond or two.
    overrides = {"mapping": {"max_linear_accel": 20.0}}
    delayed = {arm: ["--latency-ms", "40"] for arm in ARM_NAMES}
    base = run_session(tmp_path, name="base", duration_s=10.0, overrides=overrides)
    slow = run_session(
        tmp_path, name="lat40", duration_s=10.0, overrides=overrides, sim_args=delayed
    )
    a = np.concatenate([response_ms(base, arm) for arm in ARM_NAMES])
    b = np.concatenate([response_ms(slow, arm) for arm in ARM_NAMES])
    assert a.size >= 12 and b.size >= 12, (a, b)
    rise = float(np.median(b) - np.median(a))
    print(
        f"response time median {np.median(a):.1f} ms ({a.size} onsets) -> {np.median(b):.1f} ms "
        f"({b.size}) with 40 ms controller latency: +{rise:.1f} ms; {base.health_text()} | "
        f"{slow.health_text()}"
    )
    check(
        abs(rise - 40.0) <= 3.0,
        f"response time rose by {rise:.1f} ms (median {np.median(a):.1f} -> "
        f"{np.median(b):.1f} ms over {a.size} / {b.size} onsets); expected 40 ± 3 ms",
        base,
        slow,
    )
    assert 10.0 < float(np.median(a)) < 100.0  # the pipeline's own response, for the record


def test_constant_tcp_offset_is_measured_as_positional_error(tmp_path: Path) -> None:
    """A 4 mm offset of the reported TCP (x on the left, -z on the right) measures 4 ± 0.3 mm."""
    offsets: dict[ArmName, list[str]] = {
        "left": ["--tcp-offset-mm", "4,0,0"],
        "right": ["--tcp-offset-mm", "0,0,-4"],
    }
    run = run_session(tmp_path, name="offset", duration_s=8.0, motion="still", sim_args=offsets)
    for arm in ARM_NAMES:
        report = run.report.arms[arm]
        error = report.position_error_mm
        print(
            f"{arm}: positional error {error.mean} mm over {error.n} settled windows "
            f"({report.settled_s:.1f} s); {run.health_text()}"
        )
        assert report.settled_windows >= 2, (arm, report.settled_windows, report.settled_s)
        assert error.mean is not None
        check(
            abs(error.mean - 4.0) <= 0.3,
            f"{arm}: positional error {error.mean:.2f} mm over {error.n} settled windows "
            f"({report.settled_s:.1f} s); expected 4 ± 0.3 mm",
            run,
        )


def test_one_arm_delay_is_measured_as_inter_arm_lag(tmp_path: Path) -> None:
    """15 ms of latency on the right controller only measures as 15 ± 2 ms inter-arm lag."""
    run = run_session(
        tmp_path,
        name="lag",
        duration_s=8.0,
        # Both hands sweep ±50 mm together, so both arms follow the same path. (In `sinusoid`
        # the 20 mm, 0.5 Hz axis moves so little against each hand's own slow tracking
        # wobble that it can look 10-30 ms early or late on one arm.)
        motion="sweep",
        sim_args={"right": ["--latency-ms", "15"]},
    )
    sync = run.report.synchrony
    print(f"inter-arm lag {sync.lag_ms} ms, peak r {sync.lag_corr}; {run.health_text()}")
    assert sync.lag_ms is not None and sync.lag_corr is not None
    check(
        abs(sync.lag_ms - 15.0) <= 2.0 and sync.lag_meaningful,
        f"inter-arm lag {sync.lag_ms:.2f} ms (peak r = {sync.lag_corr:.2f}); expected 15 ± 2 ms",
        run,
    )


def _child_session(tmp_path: Path, sig: signal.Signals) -> tuple[Path, int]:
    """Run ``python -m teleop run`` against the simulators, then stop it with ``sig``."""
    with ExitStack() as stack:
        tracking = stack.enter_context(
            SimProcess(
                ["tracking", "--port", "0", "--motion", "jabs"],
                stderr_path=tmp_path / "tracking.log",
                name="tracking",
            )
        )
        stack.enter_context(ur_simulators(tmp_path, hosts=CHILD_HOSTS))
        settings = gt_settings(tracking.ready["url"], tmp_path / "sessions", hosts=CHILD_HOSTS)
        config = write_settings(tmp_path / "cfg.toml", settings)
        proc = stack.enter_context(daemon_process(config, tmp_path / "daemon.log"))
        path = wait_for_session(tmp_path / "sessions", 32 * 1024, timeout_s=20.0)
        assert path is not None, (tmp_path / "daemon.log").read_text()
        time.sleep(2.0)  # a few more chunks, while both arms stream
        code = stop_process(proc, sig, timeout_s=15.0)
    return path, code


def test_sigterm_leaves_a_complete_file_that_analyzes(tmp_path: Path) -> None:
    """A daemon stopped by SIGTERM exits 0 and its file is complete and analyzes."""
    path, code = _child_session(tmp_path, signal.SIGTERM)
    assert code == 0, (tmp_path / "daemon.log").read_text()[-2000:]
    session = load_session(path, progress=False)
    assert session.complete and not session.truncated, session.notes
    report = analyze(session)
    assert report.complete and not report.truncated
    assert report.frames.frames > 100
    assert all(report.arms[arm].setpoints > 100 for arm in ARM_NAMES)
    assert not format_report(report).startswith("WARNING")


def test_sigkill_leaves_a_file_read_up_to_its_last_chunk(tmp_path: Path) -> None:
    """A daemon killed by SIGKILL leaves a file read up to its last chunk, reported truncated."""
    path, code = _child_session(tmp_path, signal.SIGKILL)
    assert code == -signal.SIGKILL
    session = load_session(path, progress=False)
    assert session.truncated and not session.complete
    assert len(session.frames) > 100  # the complete chunks were read
    report = analyze(session)
    assert report.truncated
    text = format_report(report)
    assert text.startswith("WARNING: truncated recording")
    assert any("last complete chunk" in note for note in report.notes), report.notes


def test_recording_loses_no_message_in_a_20_s_session(tmp_path: Path) -> None:
    """Over a 20 s demo session the recorder drops nothing: every processed frame and every
    set-point sent is in the file."""
    run = run_session(tmp_path, name="long", duration_s=20.0, motion="demo")
    assert run.exit_code == 0
    assert run.recorder_dropped == 0
    assert run.session.complete and run.session.recorder[-1]["dropped"] == 0
    assert run.frames_processed > 20 * 100
    assert run.session.counts["/hands"] == run.frames_processed
    for arm in ARM_NAMES:
        assert run.session.counts[f"/{arm}/setpoint"] == run.setpoints[arm] > 1000
