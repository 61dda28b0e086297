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
            "Measure a recorded session: response time, positional error, control-loop "
            "latency, inter-arm synchrony, gripper reliability, frame loss and rates."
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
    args = build_parser().parse_args(argv)
    if args.gain is not None and not args.gain > 0:
        return _fail(f"--gain must be > 0, got {args.gain}")
    # Imports here keep ``teleop --help`` fast; numpy is only needed to analyse.
    from teleop.toolkit.plots import require_matplotlib, write_plots
    from teleop.toolkit.report import AnalysisConfig, analyze, format_report
    from teleop.toolkit.session import load_session

    try:
        if args.plots is not None:
            require_matplotlib()  # fail before a long read
        session = load_session(args.session, progress=args.progress)
        report = analyze(session, AnalysisConfig(gain=args.gain))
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
