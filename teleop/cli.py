"""The `teleop` command line.

    teleop run [--config FILE]            the daemon
    teleop demo [--duration S]            simulators + daemon + report, all on loopback
    teleop check-config FILE              validate and print the effective settings
    teleop sim tracking|ur ...            the tracking-service and UR controller simulators
    teleop calibrate --arm left|right|both
    teleop analyze SESSION.mcap           the measurement toolkit
    teleop replay SESSION.mcap|REC.jsonl[.gz]
    teleop halt|resume|reset|status       operator commands to the running daemon

Exit codes: 0 success, 1 runtime failure, 2 bad usage or bad configuration.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from teleop.errors import ConfigError, TeleopError
from teleop.settings import Settings, load_settings, settings_to_toml

DEFAULT_CONFIG = "settings.toml"


def _load(path: str | None) -> Settings:
    """The settings file given, else ./settings.toml when present, else the defaults."""
    if path is None and Path(DEFAULT_CONFIG).is_file():
        path = DEFAULT_CONFIG
    return load_settings(path)


def _fail(message: str, code: int) -> int:
    print(f"teleop: error: {message}", file=sys.stderr)
    return code


def cmd_check_config(args: argparse.Namespace) -> int:
    settings = load_settings(args.file)
    print(f"# {args.file}: valid; effective settings follow")
    print(settings_to_toml(settings))
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from teleop.logs import configure_logging
    from teleop.service import run_service

    settings = _load(args.config)
    configure_logging(settings.logging.level, settings.logging.format)
    return run_service(settings)


def cmd_demo(args: argparse.Namespace) -> int:
    from teleop.demo import run_demo

    return run_demo(
        duration_s=args.duration, config=args.config, keep=args.keep, verbose=args.verbose
    )


def cmd_operator(args: argparse.Namespace) -> int:
    from teleop.control import default_socket_path, send_command

    settings = _load(args.config)
    path = args.socket or settings.control.socket or default_socket_path()
    reply = send_command(path, args.command)
    print(json.dumps(reply, indent=2))
    return 0 if reply.get("ok") else 1


def cmd_sim(args: argparse.Namespace, rest: list[str]) -> int:
    if args.kind == "tracking":
        from teleop.sim.tracking import main as tracking_main

        return tracking_main(rest)
    from teleop.sim.ur.cli import main as ur_main

    return ur_main(rest)


def cmd_analyze(rest: list[str]) -> int:
    from teleop.toolkit.cli import main as analyze_main

    return analyze_main(rest)


def cmd_calibrate(args: argparse.Namespace) -> int:
    from teleop.calibrate_flow import run_calibrate

    return run_calibrate(
        config=args.config,
        arm=args.arm,
        points=args.points,
        trigger=args.trigger,
        out_dir=args.out,
        move=args.move,
        timeout_s=args.timeout,
    )


def cmd_replay(args: argparse.Namespace) -> int:
    from teleop.replay import run_replay

    return run_replay(
        Path(args.source),
        config=args.config,
        realtime=args.realtime,
        out=Path(args.out) if args.out else None,
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="teleop", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("run", help="run the daemon")
    p.add_argument("--config", help="settings file (default ./settings.toml or built-ins)")

    p = sub.add_parser("demo", help="run the simulated demo and print its report")
    p.add_argument("--duration", type=float, default=20.0, help="seconds of teleoperation")
    p.add_argument("--config", help="settings file (default: the built-in simulation setup)")
    p.add_argument("--keep", help="directory to keep the session recording in")
    p.add_argument("--verbose", action="store_true", help="show the daemon's log lines")

    p = sub.add_parser("check-config", help="validate a settings file")
    p.add_argument("file")

    p = sub.add_parser("sim", help="run a simulator", add_help=False)
    p.add_argument("kind", choices=["tracking", "ur"])

    sub.add_parser("analyze", help="analyse a recorded session", add_help=False)

    p = sub.add_parser("calibrate", help="calibrate the hand-to-robot mapping")
    p.add_argument("--arm", choices=["left", "right", "both"], default="both")
    p.add_argument("--points", type=int, default=3, help="points per arm (>= 2)")
    p.add_argument("--trigger", choices=["still", "pinch"], default="still")
    p.add_argument("--config")
    p.add_argument("--out", help="directory for the calibration files")
    moving = p.add_mutually_exclusive_group()
    moving.add_argument(
        "--move",
        dest="move",
        action="store_true",
        default=None,
        help="move the arm to each calibration point (default on loopback hosts)",
    )
    moving.add_argument(
        "--manual",
        dest="move",
        action="store_false",
        help="never move the arm: the operator jogs it to each point",
    )
    p.add_argument("--timeout", type=float, default=30.0, help="seconds to wait for each capture")

    p = sub.add_parser("replay", help="feed a recording through the pipeline offline")
    p.add_argument("source")
    p.add_argument("--config")
    p.add_argument("--realtime", action="store_true", help="keep the recorded timing")
    p.add_argument("--out", help="write the replayed session to this MCAP file")

    for name in ("halt", "resume", "reset", "status"):
        p = sub.add_parser(name, help=f"send '{name}' to the running daemon")
        p.add_argument("--config")
        p.add_argument("--socket", help="control socket path")
    return parser


# Commands after which the process ends at once (see `console_main`).
_FAST_EXIT_COMMANDS = frozenset({"run", "demo", "calibrate"})


def console_main() -> None:
    """The console-script entry point: `main`, then a prompt exit after run/demo/calibrate.

    ur_rtde's destructors hold the GIL for about a second per interface, and they run at
    interpreter exit; by then every link is closed, the arms are stopped and the recording is
    flushed, so the process flushes its streams and leaves without running them.
    """
    argv = sys.argv[1:]
    code = main(argv)
    if argv and argv[0] in _FAST_EXIT_COMMANDS:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    raise SystemExit(code)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    # `sim` and `analyze` pass the rest of the line to their own parsers.
    if argv and argv[0] == "analyze":
        return _guard(lambda: cmd_analyze(argv[1:]))
    if argv and argv[0] == "sim" and len(argv) > 1 and argv[1] in ("tracking", "ur"):
        args = argparse.Namespace(kind=argv[1])
        return _guard(lambda: cmd_sim(args, argv[2:]))
    args = parser.parse_args(argv)
    handlers = {
        "run": cmd_run,
        "demo": cmd_demo,
        "check-config": cmd_check_config,
        "calibrate": cmd_calibrate,
        "replay": cmd_replay,
        "halt": cmd_operator,
        "resume": cmd_operator,
        "reset": cmd_operator,
        "status": cmd_operator,
    }
    if args.command == "sim":
        parser.parse_args(["sim", "--help"])
    return _guard(lambda: handlers[args.command](args))


def _guard(call: Callable[[], int]) -> int:
    try:
        result = call()
    except ConfigError as exc:
        return _fail(str(exc), 2)
    except TeleopError as exc:
        return _fail(str(exc), 1)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # e.g. `teleop check-config FILE | head`
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    return result
