"""``teleop sim ur``: run one UR controller simulator until SIGTERM/SIGINT.

When every port listens it prints exactly one JSON line to stdout,
``{"event": "ready", "host": "127.0.0.1", "pid": 1234}``, and flushes, so a spawner can wait
for it. Logs go to stderr. Exit status 0 on a signal, 2 on bad arguments, 1 when a port
cannot be bound.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import logging
import os
import signal
import sys
import threading
from types import FrameType

from teleop.realtime import set_thread_priority
from teleop.sim.ur.server import ControllerSimulator

log = logging.getLogger("teleop.sim.ur")


def _offset(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected DX,DY,DZ in mm, got {text!r}") from None
    if len(values) != 3 or not all(abs(v) < 1e4 for v in values):
        raise argparse.ArgumentTypeError(f"expected three finite numbers DX,DY,DZ, got {text!r}")
    return values[0], values[1], values[2]


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value > 0 or value > 2000:
        raise argparse.ArgumentTypeError(f"expected a rate in (0, 2000] Hz, got {text!r}")
    return value


def _latency(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected milliseconds, got {text!r}") from None
    if not 0 <= value <= 10_000:
        raise argparse.ArgumentTypeError(f"expected a latency in [0, 10000] ms, got {text!r}")
    return value


def _priority(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer 0..99, got {text!r}") from None
    if not 0 <= value <= 99:
        raise argparse.ArgumentTypeError(f"expected a priority in 0..99, got {text!r}")
    return value


def _host(text: str) -> str:
    try:
        address = ipaddress.ip_address(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an IPv4 address, got {text!r}") from None
    if address.version != 4:
        raise argparse.ArgumentTypeError(f"expected an IPv4 address, got {text!r}")
    return text


def build_parser(prog: str = "teleop sim ur") -> argparse.ArgumentParser:
    """The argument parser (exposed so the main CLI can embed it)."""
    parser = argparse.ArgumentParser(
        prog=prog, description="Simulate a UR e-Series (UR3e) controller for ur_rtde."
    )
    parser.add_argument("--host", type=_host, required=True, help="address to serve on")
    parser.add_argument("--record", metavar="FILE", help="write commands/events as JSON lines")
    parser.add_argument(
        "--latency-ms", type=_latency, default=0.0, help="delay before inputs take effect"
    )
    parser.add_argument(
        "--tcp-offset-mm",
        type=_offset,
        default=(0.0, 0.0, 0.0),
        metavar="DX,DY,DZ",
        help="constant offset added to the reported actual TCP position",
    )
    parser.add_argument(
        "--contact-surface-z",
        type=float,
        default=None,
        metavar="METRES",
        help="a virtual horizontal surface at this base-frame height: moveUntilContact stops "
        "where the TCP reaches it (without it, moveUntilContact fails as not modelled)",
    )
    parser.add_argument(
        "--no-remote-control",
        action="store_true",
        help="answer 'false' to the dashboard's 'is in remote control'",
    )
    parser.add_argument("--rate", type=_positive, default=500.0, help="control rate in Hz")
    parser.add_argument(
        "--realtime-priority",
        type=_priority,
        default=0,
        metavar="N",
        help="run every thread at SCHED_FIFO priority N (1..99; 0 = normal scheduling), as a "
        "real controller runs on its own machine: above the daemon's, a busy host then starves "
        "the daemon before the 'controller' (default 0; teleop demo, the tests and the bench "
        "pass 30)",
    )
    parser.add_argument("--log-level", default="INFO", help="stderr log level (default INFO)")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run a simulator until SIGTERM or SIGINT; see the module docstring."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # argparse: --help (0) or a usage error (2)
        return exc.code if isinstance(exc.code, int) else 2
    logging.basicConfig(
        stream=sys.stderr,
        level=getattr(logging, str(args.log_level).upper(), logging.INFO),
        format="%(asctime)s %(levelname)s %(name)s[" + args.host + "]: %(message)s",
    )
    if args.realtime_priority:
        # Before any thread starts: the simulator's threads inherit the calling thread's policy.
        why_not = set_thread_priority(args.realtime_priority, reset_on_fork=False)
        if why_not is not None:
            log.warning("real-time priority %d not set: %s", args.realtime_priority, why_not)
    sim = ControllerSimulator(
        args.host,
        rate_hz=args.rate,
        latency_ms=args.latency_ms,
        tcp_offset_mm=args.tcp_offset_mm,
        remote_control=not args.no_remote_control,
        record_path=args.record,
        contact_surface_z=args.contact_surface_z,
    )
    done = threading.Event()

    def _on_signal(signum: int, _frame: FrameType | None) -> None:
        log.info("signal %d: stopping", signum)
        done.set()

    previous = {sig: signal.signal(sig, _on_signal) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        try:
            sim.start()
        except OSError as exc:
            log.error("%s", exc)
            return 1
        sys.stdout.write(json.dumps({"event": "ready", "host": args.host, "pid": os.getpid()}))
        sys.stdout.write("\n")
        sys.stdout.flush()
        while not done.wait(0.5):
            pass
        return 0
    finally:
        sim.stop()
        stats = sim.cycle_stats()
        if sim.cycles:
            log.info(
                "stopped after %d cycles; lateness p99 %.0f us, max %.0f us, %d overruns",
                stats["cycles"],
                stats["lateness_p99_us"],
                stats["lateness_max_us"],
                stats["overruns"],
            )
        for sig, handler in previous.items():
            signal.signal(sig, handler)
