"""`teleop demo`: the whole pipeline against the built-in simulators, then a measured report.

It starts the tracking-service simulator and one UR controller simulator per arm as child
processes on loopback, runs the daemon in this process for ``duration_s`` seconds while the
simulated operator performs a scripted bimanual session, stops everything in order and prints
what was measured (and the toolkit's analysis of the recorded session). The operator console
is up for the whole session: its URL (with the token) is printed when the daemon has started.
"""

from __future__ import annotations

import asyncio
import shutil
import sys
import tempfile
import time
from contextlib import ExitStack
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import numpy as np

from teleop.frames import ARM_NAMES
from teleop.logs import configure_logging
from teleop.service import Service, _make_runner, tracking_stats
from teleop.settings import Settings, load_settings
from teleop.sim.processes import SimProcess


def _demo_settings(config: str | None, workdir: Path) -> Settings:
    base = load_settings(config) if config else Settings()
    data = base.model_dump(mode="json")
    data["recording"] = {"enabled": True, "directory": str(workdir)}
    data["control"] = {"socket": str(workdir / "control.sock")}
    if not config:
        # The built-in setup takes any free port, so a running daemon's console (8765) does
        # not keep the demo's from starting; the URL printed says which.
        data["console"] = {**data["console"], "port": 0}
    return Settings.model_validate(data)


def _stats(values: list[float]) -> str:
    if not values:
        return "n/a"
    a = np.asarray(values)
    return (
        f"p50 {np.percentile(a, 50):.3f}  p99 {np.percentile(a, 99):.3f}  "
        f"max {a.max():.3f} ms  (n={a.size})"
    )


def _progress(message: str) -> None:
    print(f"demo: {message}", file=sys.stderr, flush=True)


async def _drive(service: Service, duration_s: float) -> bool:
    """Run the daemon for the duration; True when it ran to the end (not signalled/faulted)."""
    task = asyncio.create_task(service.run(), name="daemon")
    started = asyncio.create_task(service.started.wait())
    await asyncio.wait({task, started}, return_when=asyncio.FIRST_COMPLETED)
    started.cancel()
    # The console's URL with its token is printed by the daemon as it starts
    # (teleop.console.actions.start_console); the console is up until the session ends.
    t0 = time.monotonic()
    next_report = t0 + 5.0
    while not task.done() and time.monotonic() - t0 < duration_s:
        await asyncio.wait({task}, timeout=0.1)
        if time.monotonic() >= next_report:
            next_report += 5.0
            m = service.metrics
            _progress(
                f"{time.monotonic() - t0:4.1f}/{duration_s:.0f} s  frames {m.frames}  "
                f"set-points L {m.setpoints['left']} R {m.setpoints['right']}  "
                f"state {service.engine.watchdog.overall_state().value}"
            )
    completed = not task.done()
    service.request_stop("demo finished" if completed else "stopped")
    await task
    return completed and service.exit_code == 0


def run_demo(
    *,
    duration_s: float = 20.0,
    config: str | None = None,
    keep: str | None = None,
    verbose: bool = False,
) -> int:
    """Run the demo; the exit code is the daemon's (0 after a clean run)."""
    workdir = Path(keep) if keep else Path(tempfile.mkdtemp(prefix="teleop-demo-"))
    workdir.mkdir(parents=True, exist_ok=True)
    settings = _demo_settings(config, workdir)
    log_file = open(workdir / "daemon.log", "w", encoding="utf-8")  # noqa: SIM115
    configure_logging(
        settings.logging.level,
        "json" if not verbose else "auto",
        stream=None if verbose else log_file,
    )
    url = urlparse(settings.tracking.url)
    _progress(f"starting simulators (work dir {workdir})")
    try:
        with ExitStack() as stack:
            sims: list[SimProcess] = []
            tracking = stack.enter_context(
                SimProcess(
                    [
                        "tracking",
                        "--host",
                        url.hostname or "127.0.0.1",
                        "--port",
                        str(url.port or 6437),
                        "--motion",
                        "demo",
                        "--rate",
                        "120",
                        "--record",
                        str(workdir / "tracking.jsonl"),
                    ],
                    stderr_path=workdir / "sim-tracking.log",
                    name="tracking",
                )
            )
            sims.append(tracking)
            for arm in ARM_NAMES:
                arm_settings = getattr(settings.arms, arm)
                if arm_settings.backend == "ur_rtde":
                    sim = stack.enter_context(
                        SimProcess(
                            [
                                "ur",
                                "--host",
                                arm_settings.host,
                                "--record",
                                str(workdir / f"ur-{arm}.jsonl"),
                            ],
                            stderr_path=workdir / f"sim-ur-{arm}.log",
                            name=f"ur-{arm}",
                        )
                    )
                    sims.append(sim)
            _progress(
                f"simulators ready: tracking {tracking.ready.get('url', '')}, "
                f"UR controllers on {settings.arms.left.host} and {settings.arms.right.host}"
            )
            _progress(f"running the daemon for {duration_s:.0f} s")
            with _make_runner(settings) as runner:
                service = Service(settings)
                completed = runner.run(_drive(service, duration_s))
            for sim in sims:  # all at once; the ExitStack then waits for each
                sim.signal_stop()
        _progress("simulators stopped")
    finally:
        log_file.close()
    _print_summary(service)
    if completed and service.session_path is not None:
        _print_analysis(service.session_path)
    print(f"\nsession recording: {service.session_path}\nlogs: {workdir / 'daemon.log'}")
    if not keep and not completed:
        shutil.rmtree(workdir, ignore_errors=True)
    return service.exit_code or 0


def _print_summary(service: Service) -> None:
    m = service.metrics
    stats = tracking_stats(service.tracking.stats)
    print("\nteleop demo: measured")
    print(f"  frames received      {m.frames}")
    print(f"  frames dropped       {service.intake.dropped} (intake queue)")
    print(f"  frames invalid       {stats.get('invalid_total', 0)}")
    for arm in ARM_NAMES:
        print(f"  set-points {arm:<5}     {m.setpoints[arm]}")
    for arm in ARM_NAMES:
        print(f"  loop latency {arm:<5}   {_stats(list(m.latency_ms[arm]))}")
    print(f"  inter-arm skew       {_stats(list(m.skew_ms))}")


def tracking_error_mm(session: Any, arm: str) -> tuple[np.ndarray, float] | None:
    """|TCP - commanded target| (mm) at each telemetry sample after the first second.

    The target is the mapped hand path (after clamp and motion limits), interpolated at the
    telemetry read times and shifted by the lag that best aligns the two paths (returned, s),
    so the figure is the path error rather than the servo's constant delay.
    """
    data = session.arms[arm]
    targets, telemetry = data.targets, data.telemetry
    if len(targets) < 10 or len(telemetry) < 10:
        return None
    t_target = targets.frame_received_ns / 1e9
    t_tcp = telemetry.read_ns / 1e9
    keep = t_tcp > t_tcp[0] + 1.0
    if keep.sum() < 10:
        return None
    best: tuple[np.ndarray, float] | None = None
    for lag_ms in range(0, 201, 2):
        shifted = t_tcp[keep] - lag_ms / 1e3
        ref = np.stack([np.interp(shifted, t_target, targets.pose[:, i]) for i in range(3)], 1)
        err = np.linalg.norm(telemetry.tcp_pose[keep, :3] - ref, axis=1) * 1e3
        if best is None or float(np.mean(err)) < float(np.mean(best[0])):
            best = (err, lag_ms / 1e3)
    return best


def _print_analysis(path: Path) -> None:
    from teleop.toolkit.report import analyze, format_report
    from teleop.toolkit.session import load_session

    try:
        session = load_session(path)
        report: Any = analyze(session)
    except Exception as exc:  # the demo still succeeded; say why there is no analysis
        print(f"\nanalysis failed: {exc}")
        return
    print("  tracking error (mapped hand path vs simulated TCP, at the best-aligning lag):")
    for arm in ARM_NAMES:
        result = tracking_error_mm(session, arm)
        if result is None:
            print(f"    {arm:<5}  n/a (too little data)")
            continue
        err, lag = result
        print(
            f"    {arm:<5}  mean {err.mean():.2f}  p95 {np.percentile(err, 95):.2f}  "
            f"max {err.max():.2f} mm  at lag {lag * 1e3:.0f} ms  (n={err.size})"
        )
    print()
    print(format_report(report))
