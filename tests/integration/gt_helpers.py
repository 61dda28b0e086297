"""Helpers for the toolkit's ground-truth tests: a real session with a known injected fault.

`run_session` spawns one UR controller simulator per arm as a child process (`SimProcess`,
addresses 127.0.0.81 / 127.0.0.82 unless told otherwise, extra simulator flags per arm such as
``--latency-ms 40`` or ``--tcp-offset-mm 4,0,0``), runs the tracking simulator in-process
(`TrackingSimulator`, a real WebSocket server on an ephemeral port, playing a scripted motion)
and the daemon in-process (`Service` with the ur_rtde backend: the real library talks to the
simulators over loopback), records the session into a temporary directory, stops everything in
order and returns the recorded session read back with the toolkit (`load_session` +
`analyze`), together with the daemon's own counters and the simulators' real-time health.

Real-time health matters because the simulators *are* the ground truth: the injected latency
and the servo model are only what they claim while the simulator's 500 Hz control loop keeps
its deadlines. On a shared, overloaded machine (several test suites on 2 cores) its cycles run
tens of ms late and a measurement can miss its tolerance for that reason alone; each simulator
logs its cycle lateness when it stops, and `SimHealth.realtime` says whether it held up.

`daemon_process` runs ``python -m teleop run --config FILE`` as a child for the signal tests.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from teleop.frames import ARM_NAMES, ArmName
from teleop.logs import configure_logging
from teleop.service import Service
from teleop.settings import Settings, settings_to_toml
from teleop.sim.processes import SimProcess
from teleop.sim.tracking import TrackingSimulator
from teleop.toolkit.report import AnalysisConfig, Report, analyze
from teleop.toolkit.session import Session, load_session

HOSTS: dict[ArmName, str] = {"left": "127.0.0.81", "right": "127.0.0.82"}
F64 = NDArray[np.float64]

# A simulator held real time when no cycle fell 20 periods behind (its "overruns") and the
# 99th percentile of its cycle lateness stayed below this. With only this test's processes on
# the 2-core machine it is 2-2.5 ms; with other suites running it reaches 15-40 ms, and then
# common-mode stalls of both simulators pull the measured inter-arm lag toward 0.
MAX_REALTIME_P99_US = 4_000.0


def gt_settings(
    url: str,
    workdir: Path,
    *,
    hosts: Mapping[ArmName, str] = HOSTS,
    overrides: Mapping[str, Mapping[str, Any]] | None = None,
) -> Settings:
    """Settings for a ground-truth session: ur_rtde arms on ``hosts``, no grippers, quiet logs.

    A slow robot-side watchdog (5 Hz) and a lenient telemetry staleness limit (1 s) keep a
    scheduling stall of the shared test machine from stopping a controller's program or
    dropping an arm link mid-measurement; neither is what these tests measure.
    ``overrides`` are merged into the top-level tables (one level deep: ``{"mapping": {...}}``).
    """
    arm = {
        "backend": "ur_rtde",
        "gripper": "none",
        "watchdog_min_hz": 5.0,
        "telemetry_stale_s": 1.0,
    }
    data: dict[str, Any] = {
        "tracking": {"url": url, "backoff_initial_s": 0.05, "backoff_max_s": 0.2},
        "arms": {name: {**arm, "host": hosts[name]} for name in ARM_NAMES},
        "recording": {"enabled": True, "directory": str(workdir)},
        "control": {"socket": str(workdir / "control.sock")},
        "logging": {"level": "warning", "format": "json", "metrics_interval_s": 1.0},
        "loop": {"uvloop": False},
        "mapping": {"calibration_dir": str(workdir / "calibration")},
    }
    for key, table in (overrides or {}).items():
        data[key] = {**data.get(key, {}), **table}
    return Settings.model_validate(data)


# ---------------------------------------------------------------------------- simulators

_STATS = re.compile(
    r"stopped after (\d+) cycles; lateness p99 (\d+) us, max (\d+) us, (\d+) overruns"
)


@dataclass(frozen=True)
class SimHealth:
    """A UR simulator's control-loop timing, from the line it logs when it stops."""

    cycles: int
    lateness_p99_us: float
    lateness_max_us: float
    overruns: int

    @property
    def realtime(self) -> bool:
        """True when its control loop kept its deadlines well enough to be ground truth."""
        return self.overruns == 0 and self.lateness_p99_us <= MAX_REALTIME_P99_US

    def __str__(self) -> str:
        return (
            f"{self.cycles} cycles, lateness p99 {self.lateness_p99_us / 1e3:.1f} ms, "
            f"max {self.lateness_max_us / 1e3:.1f} ms, {self.overruns} overruns"
        )


def sim_health(log: Path) -> SimHealth | None:
    """The timing a stopped simulator logged to ``log`` (None when it logged none)."""
    if not log.exists():
        return None
    found = _STATS.findall(log.read_text(errors="replace"))
    if not found:
        return None
    cycles, p99, mx, overruns = found[-1]
    return SimHealth(int(cycles), float(p99), float(mx), int(overruns))


@contextlib.contextmanager
def ur_simulators(
    workdir: Path,
    *,
    hosts: Mapping[ArmName, str] = HOSTS,
    args: Mapping[ArmName, Sequence[str]] | None = None,
) -> Iterator[dict[ArmName, SimProcess]]:
    """One UR controller simulator child process per arm (log ``ur-<arm>.log``), SIGTERM-ed on
    exit."""
    with contextlib.ExitStack() as stack:
        sims: dict[ArmName, SimProcess] = {}
        for arm in ARM_NAMES:
            extra = list((args or {}).get(arm, ()))
            sims[arm] = stack.enter_context(
                SimProcess(
                    ["ur", "--host", hosts[arm], *extra],
                    stderr_path=workdir / f"ur-{arm}.log",
                    name=f"ur-{arm}",
                )
            )
        yield sims


# ------------------------------------------------------------------- in-process sessions


@dataclass
class GroundTruthRun:
    """A finished session: the file, what the toolkit measured, the daemon's counters."""

    path: Path
    session: Session
    report: Report
    exit_code: int | None
    frames_processed: int
    setpoints: dict[str, int]
    intake_dropped: int
    recorder_written: int | None
    recorder_dropped: int | None
    health: dict[ArmName, SimHealth | None]

    @property
    def realtime(self) -> bool:
        """Both simulators held real time during the session."""
        return all(h is not None and h.realtime for h in self.health.values())

    def health_text(self) -> str:
        """The simulators' timing, for assertion messages."""
        return "; ".join(f"{arm} simulator: {h}" for arm, h in self.health.items())


async def _serve(
    settings_for: Callable[[str], Settings],
    session_path: Path,
    duration_s: float,
    motion: str,
    seed: int,
) -> Service:
    async with TrackingSimulator("127.0.0.1", 0, motion=motion, seed=seed) as sim:
        settings = settings_for(sim.url)
        service = Service(
            settings,
            session_path=session_path,
            control_path=settings.control.socket,
            install_signal_handlers=False,
        )
        task = asyncio.create_task(service.run(), name="daemon")
        started = asyncio.create_task(service.started.wait())
        await asyncio.wait({task, started}, timeout=20.0, return_when=asyncio.FIRST_COMPLETED)
        started.cancel()
        if task.done():
            raise RuntimeError(f"daemon ended before it started (exit {task.result()})")
        await asyncio.wait({task}, timeout=duration_s)
        service.request_stop("ground-truth run finished")
        await asyncio.wait_for(task, timeout=15.0)
        return service


def run_session(
    workdir: Path,
    *,
    name: str,
    duration_s: float,
    motion: str = "jabs",
    seed: int = 0,
    sim_args: Mapping[ArmName, Sequence[str]] | None = None,
    hosts: Mapping[ArmName, str] = HOSTS,
    overrides: Mapping[str, Mapping[str, Any]] | None = None,
    config: AnalysisConfig | None = None,
) -> GroundTruthRun:
    """Record one session of ``duration_s`` against fresh simulators and analyze it.

    The daemon's logs (warning level, JSON) go to ``<workdir>/<name>/daemon.log``.
    """
    run_dir = workdir / name
    run_dir.mkdir(parents=True, exist_ok=True)
    session_path = run_dir / "session.mcap"

    def settings_for(url: str) -> Settings:
        return gt_settings(url, run_dir, hosts=hosts, overrides=overrides)

    with (run_dir / "daemon.log").open("w", encoding="utf-8") as log:
        configure_logging("warning", "json", stream=log)
        try:
            with ur_simulators(run_dir, hosts=hosts, args=sim_args):
                service = asyncio.run(_serve(settings_for, session_path, duration_s, motion, seed))
        finally:
            configure_logging("warning", "json", stream=sys.__stderr__)
    session = load_session(session_path, progress=False)
    stats = service.recorder.stats() if service.recorder is not None else None
    return GroundTruthRun(
        path=session_path,
        session=session,
        report=analyze(session, config),
        exit_code=service.exit_code,
        frames_processed=service.metrics.frames,
        setpoints=dict(service.metrics.setpoints),
        intake_dropped=service.intake.dropped,
        recorder_written=stats.written if stats is not None else None,
        recorder_dropped=stats.dropped if stats is not None else None,
        health={arm: sim_health(run_dir / f"ur-{arm}.log") for arm in ARM_NAMES},
    )


def response_ms(run: GroundTruthRun, arm: ArmName) -> F64:
    """The paired response times (ms) the toolkit measured for one arm."""
    return np.asarray(run.report.details[arm].get("response_ms", np.empty(0)), dtype=float)


# ------------------------------------------------------------------------ daemon as a child


def write_settings(path: Path, settings: Settings) -> Path:
    """Write ``settings`` as TOML for ``python -m teleop run --config``; returns ``path``."""
    path.write_text(settings_to_toml(settings), encoding="utf-8")
    return path


@contextlib.contextmanager
def daemon_process(config: Path, log: Path) -> Iterator[subprocess.Popen[bytes]]:
    """``python -m teleop run --config FILE`` as a child (cwd: the file's directory, output to
    ``log``); SIGKILL-ed on exit if still alive."""
    env = dict(os.environ)
    env.setdefault("PYTHONUNBUFFERED", "1")
    with log.open("wb") as out:
        proc = subprocess.Popen(
            [sys.executable, "-m", "teleop", "run", "--config", str(config)],
            stdout=out,
            stderr=subprocess.STDOUT,
            cwd=str(config.parent),
            env=env,
        )
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)


def wait_for_session(directory: Path, min_bytes: int, timeout_s: float) -> Path | None:
    """The daemon's session file in ``directory`` once it holds ``min_bytes`` (else None)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for path in directory.glob("session-*.mcap"):
            if path.stat().st_size >= min_bytes:
                return path
        time.sleep(0.05)
    return None


def stop_process(proc: subprocess.Popen[bytes], sig: signal.Signals, timeout_s: float) -> int:
    """Send ``sig`` and return the exit code (SIGKILL after ``timeout_s``: then -9)."""
    proc.send_signal(sig)
    try:
        return proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)
        return -9
