"""``teleop analyze SESSION.mcap [--json FILE] [--plots DIR]``.

:func:`main` takes the arguments after ``analyze``; the top-level ``teleop`` command delegates
to it. Exit status: 0 with the report printed, 1 when the recording cannot be read or plots
cannot be made (one line on stderr: ``teleop analyze: error: ...``), 2 for bad arguments.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from teleop.errors import TeleopError

__all__ = ["build_parser", "main"]

PROG = "teleop analyze"


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``teleop analyze``."""
    p = argparse.ArgumentParser(
        prog=PROG,
        description=(
            "Measure a recorded session: response time, positional error (settled and in "
            "motion), command -> TCP delay, control-loop latency, inter-arm synchrony, gripper "
            "reliability, frame loss and rates."
        ),
    )
    p.add_argument("session", type=Path, help="the session recording (.mcap)")
    p.add_argument(
        "--json", type=Path, metavar="FILE", help="also write the report as JSON ('-' = stdout)"
    )
    p.add_argument(
        "--plots", type=Path, metavar="DIR", help="write PNG plots into DIR (needs matplotlib)"
    )
    p.add_argument(
        "--gain",
        type=float,
        default=None,
        help="robot mm per hand mm for the TCP onset threshold (default: estimated per arm)",
    )
    p.add_argument(
        "--commands",
        action="append",
        default=[],
        metavar="ARM=FILE",
        help=(
            "a UR controller simulator's --record file for ARM (left/right): every servoL it "
            "received, the command stream for that arm's command -> TCP delay instead of "
            "/ARM/setpoint (same machine, same clock); repeat for both arms"
        ),
    )
    t = p.add_argument_group(
        "thresholds",
        "default: the session's recorded settings (/settings), else the daemon's defaults; "
        "the report lists every value used and where it came from",
    )
    t.add_argument(
        "--min-confidence",
        type=float,
        metavar="C",
        help="hand confidence gate of the grab gesture (default: safety.min_confidence)",
    )
    t.add_argument(
        "--grab-close",
        type=float,
        metavar="G",
        help="grab strength that closes (default: safety.grab_close_at)",
    )
    t.add_argument(
        "--grab-open",
        type=float,
        metavar="G",
        help="grab strength that opens (default: safety.grab_open_at)",
    )
    t.add_argument(
        "--grip-debounce",
        type=float,
        metavar="S",
        help="seconds a grab transition must hold (default: safety.grip_debounce_s)",
    )
    t.add_argument(
        "--onset-speed",
        type=float,
        metavar="MM_S",
        help="hand speed of a motion onset, mm/s (default: safety.still_speed_mm_s)",
    )
    t.add_argument(
        "--onset-confirm",
        type=float,
        metavar="K",
        help="a motion's peak must reach K x the onset speed (default: 2)",
    )
    t.add_argument(
        "--settle-speed",
        type=float,
        metavar="MM_S",
        help="reference and TCP speed below which they are settled, mm/s "
        "(default: safety.still_speed_mm_s / 3)",
    )
    t.add_argument(
        "--settle-min",
        type=float,
        metavar="S",
        help="shortest settled window, s (default: 0.3)",
    )
    t.add_argument(
        "--lag-max-ci",
        type=float,
        metavar="MS",
        help="the inter-arm lag is meaningful when its 95 %% CI is within ± MS (default: 2)",
    )
    t.add_argument(
        "--tcp-clock",
        choices=("auto", "read"),
        default="auto",
        help="TCP sample times: the controller's timestamps on the host clock (auto) or the "
        "daemon's read times (default: auto)",
    )
    p.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="show a progress line while reading (default: on a terminal or for large files)",
    )
    return p


def _fail(message: str) -> int:
    print(f"{PROG}: error: {message}", file=sys.stderr)
    return 1


def main(argv: list[str] | None = None) -> int:
    """Run ``teleop analyze``; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.gain is not None and not args.gain > 0:
        return _fail(f"--gain must be > 0, got {args.gain}")
    for name, lo, hi in (
        ("min_confidence", 0.0, 1.0),
        ("grab_close", 0.0, 1.0),
        ("grab_open", 0.0, 1.0),
        ("grip_debounce", 0.0, 5.0),
        ("onset_speed", 1e-9, 1e4),
        ("onset_confirm", 1.0, 100.0),
        ("settle_speed", 1e-9, 1e4),
        ("settle_min", 1e-3, 60.0),
        ("lag_max_ci", 1e-3, 1e3),
    ):
        value = getattr(args, name)
        if value is not None and not lo <= value <= hi:
            flag = "--" + name.replace("_", "-")
            parser.error(f"{flag} must be within [{lo:g}, {hi:g}], got {value}")
    arms: dict[str, Path] = {}
    for item in args.commands:
        arm, sep, file = item.partition("=")
        if not sep or arm not in ("left", "right") or not file:
            parser.error(f"--commands expects left=FILE or right=FILE, got {item!r}")
        if not Path(file).is_file():
            parser.error(f"--commands {arm}: {file} does not exist or is not a file")
        arms[arm] = Path(file)
    # Imports here keep ``teleop --help`` fast; numpy is only needed to analyse.
    from teleop.toolkit.commands import CommandStream, load_controller_record
    from teleop.toolkit.plots import require_matplotlib, write_plots
    from teleop.toolkit.report import AnalysisConfig, analyze, format_report
    from teleop.toolkit.session import load_session

    config = AnalysisConfig(
        gain=args.gain,
        grip_min_confidence=args.min_confidence,
        grab_close=args.grab_close,
        grab_open=args.grab_open,
        grip_debounce_s=args.grip_debounce,
        hand_onset_mm_s=args.onset_speed,
        settle_speed_mm_s=args.settle_speed,
        tcp_clock=args.tcp_clock,
        **({} if args.onset_confirm is None else {"onset_confirm": args.onset_confirm}),
        **({} if args.settle_min is None else {"settle_min_s": args.settle_min}),
        **({} if args.lag_max_ci is None else {"lag_max_ci_ms": args.lag_max_ci}),
    )

    try:
        if args.plots is not None:
            require_matplotlib()  # fail before a long read
        commands: dict[str, CommandStream] = {
            arm: load_controller_record(file) for arm, file in arms.items()
        }
        session = load_session(args.session, progress=args.progress)
        try:
            report = analyze(session, config, commands=commands)
        except ValueError as exc:  # inconsistent thresholds (grab open >= close)
            parser.error(str(exc))
        to_stdout_json = args.json is not None and str(args.json) == "-"
        if not to_stdout_json:
            sys.stdout.write(format_report(report))
        if args.json is not None:
            text = report.to_json()
            if to_stdout_json:
                sys.stdout.write(text + "\n")
            else:
                try:
                    args.json.write_text(text + "\n", encoding="utf-8")
                except OSError as exc:
                    return _fail(f"cannot write {args.json}: {exc.strerror or exc}")
        if args.plots is not None:
            for path in write_plots(report, args.plots):
                print(f"wrote {path}")
    except TeleopError as exc:
        return _fail(str(exc))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
