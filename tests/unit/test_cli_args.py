"""The `teleop` argument parser: --version, help with defaults, validation, one exit-code rule.

Everything runs `teleop.cli.main` in this process. The commands that would start something
(demo, calibrate, the analysis, the replay) are replaced by fakes that record their arguments,
so a value the parser wrongly accepts shows up as a call instead of a simulator starting.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import pytest

from teleop import __version__, cli

Calls = list[tuple[str, Any]]


@pytest.fixture
def calls(monkeypatch: pytest.MonkeyPatch) -> Calls:
    """Fakes for what starts processes or reads recordings (behind the CLI's own checks)."""
    import teleop.calibrate_flow
    import teleop.demo
    import teleop.replay
    import teleop.service
    import teleop.toolkit.cli

    seen: Calls = []

    def fake(name: str) -> Any:
        def run(*args: Any, **kwargs: Any) -> int:
            seen.append((name, {**dict(enumerate(args)), **kwargs}))
            return 0

        return run

    monkeypatch.setattr(teleop.demo, "run_demo", fake("demo"))
    monkeypatch.setattr(teleop.calibrate_flow, "run_calibrate", fake("calibrate"))
    monkeypatch.setattr(teleop.service, "run_service", fake("run"))
    monkeypatch.setattr(teleop.toolkit.cli, "main", fake("analyze"))
    monkeypatch.setattr(teleop.replay, "run_replay", fake("replay"))
    return seen


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    found: dict[str, argparse.ArgumentParser] = {}
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                found[name] = sub
                found.update({f"{name} {k}": v for k, v in _subparsers(sub).items()})
    return found


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    """`teleop --version` prints the package version and exits 0."""
    assert cli.main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"teleop {__version__}"


def test_every_argument_has_help_and_every_option_its_default() -> None:
    """Each command's help describes every argument and shows every option's default."""
    commands = _subparsers(cli.build_parser())
    assert {"run", "demo", "check-config", "sim", "calibrate", "replay", "halt"} <= set(commands)
    for name, parser in commands.items():
        text = parser.format_help()
        formatter = cli.HelpFormatter(prog=parser.prog)
        for action in parser._actions:
            if isinstance(action, argparse._HelpAction | argparse._SubParsersAction):
                continue
            assert action.help, f"teleop {name} {action.dest}: no help"
            if action.option_strings:
                shown = formatter._get_help_string(action) or ""
                assert "default" in shown, f"teleop {name} {action.option_strings}: {shown!r}"
        assert "(default: None)" not in text, name


def test_help_shows_the_actual_defaults(capsys: pytest.CaptureFixture[str]) -> None:
    """The defaults in the help are the parser's values (20 s demo, 30 s capture timeout)."""
    assert cli.main(["demo", "--help"]) == 0
    out = capsys.readouterr().out
    assert "seconds of teleoperation (default: 20.0)" in " ".join(out.split())
    assert "--verbose" in out and "(default: off)" in out
    assert cli.main(["calibrate", "--help"]) == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "(default: 30.0)" in out and "(default: both)" in out and "(default: 3)" in out


def test_sim_help_lists_the_simulators(capsys: pytest.CaptureFixture[str]) -> None:
    """`teleop sim --help` exits 0 and names both simulators; `teleop sim` alone is usage (2)."""
    assert cli.main(["sim", "--help"]) == 0
    out = capsys.readouterr().out
    assert "tracking" in out and "ur" in out and "teleop sim tracking --help" in out
    assert cli.main(["sim"]) == 2
    assert "SIMULATOR" in capsys.readouterr().err
    assert cli.main(["sim", "bogus"]) == 2


@pytest.mark.parametrize("kind", ["tracking", "ur"])
def test_simulator_help_shows_defaults(kind: str, capsys: pytest.CaptureFixture[str]) -> None:
    """The simulators' own help (delegated) exits 0 and lists each option with its default."""
    assert cli.main(["sim", kind, "--help"]) == 0
    out = capsys.readouterr().out
    assert "(default: 500.0)" in out if kind == "ur" else "(default: 6437)" in out
    assert cli.main(["sim", kind, "--no-such-option"]) == 2


def test_analyze_help_shows_defaults(capsys: pytest.CaptureFixture[str]) -> None:
    """`teleop analyze --help` exits 0, wrapped, with the defaults."""
    assert cli.main(["analyze", "--help"]) == 0
    out = capsys.readouterr().out
    assert "(default: none)" in " ".join(out.split())
    assert max(len(line) for line in out.splitlines()) <= 100


BAD_ARGUMENTS: list[tuple[list[str], str, str]] = [
    (["demo", "--duration", "-5"], "--duration", "expected seconds in (0, 86400], got '-5'"),
    (["demo", "--duration", "0"], "--duration", "got '0'"),
    (["demo", "--duration", "nan"], "--duration", "got 'nan'"),
    (["demo", "--duration", "inf"], "--duration", "got 'inf'"),
    (["demo", "--duration", "1e9"], "--duration", "in (0, 86400]"),
    (["demo", "--duration", "soon"], "--duration", "expected seconds, got 'soon'"),
    (["calibrate", "--points", "1"], "--points", "in [2, 20], got '1'"),
    (["calibrate", "--points", "21"], "--points", "got '21'"),
    (["calibrate", "--points", "2.5"], "--points", "expected a whole number, got '2.5'"),
    (["calibrate", "--timeout", "0"], "--timeout", "expected seconds in (0, 3600], got '0'"),
    (["calibrate", "--timeout", "-1"], "--timeout", "got '-1'"),
    (["calibrate", "--arm", "middle"], "--arm", "invalid choice: 'middle'"),
    (["halt", "--socket", "/tmp/" + "x" * 120], "--socket", "at most 107 bytes"),
    (["status", "--socket", ""], "--socket", "expected a socket path"),
    (["status", "--bogus"], "unrecognized arguments", "--bogus"),
    ([], "COMMAND", "required"),
    (["dance"], "COMMAND", "invalid choice: 'dance'"),
]


@pytest.mark.parametrize(
    ("argv", "argument", "fragment"),
    BAD_ARGUMENTS,
    ids=[" ".join(a) or "(nothing)" for a, _, _ in BAD_ARGUMENTS],
)
def test_bad_arguments_are_usage_errors_naming_argument_value_and_rule(
    argv: list[str], argument: str, fragment: str, calls: Calls, capsys: pytest.CaptureFixture[str]
) -> None:
    """A bad value exits 2 before anything runs; stderr names the argument, value and range."""
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert argument in err and fragment in err, err
    assert calls == [], "nothing ran"


def test_good_values_reach_the_command(calls: Calls) -> None:
    """Values inside the ranges pass through unchanged."""
    assert cli.main(["demo", "--duration", "0.5"]) == 0
    assert cli.main(["calibrate", "--points", "20", "--timeout", "3600"]) == 0
    (demo, demo_args), (calibrate, calibrate_args) = calls
    assert (demo, demo_args["duration_s"]) == ("demo", 0.5)
    assert (calibrate, calibrate_args["points"], calibrate_args["timeout_s"]) == (
        "calibrate",
        20,
        3600,
    )


def test_missing_or_unreadable_inputs_are_usage_errors(
    tmp_path: Path, calls: Calls, capsys: pytest.CaptureFixture[str]
) -> None:
    """A recording or settings file that is missing, a directory, or bad is exit 2 everywhere."""
    recording = tmp_path / "session.mcap"
    recording.write_bytes(b"not really an mcap")
    missing = str(tmp_path / "missing.mcap")
    cases: list[tuple[list[str], str]] = [
        (["analyze", missing], "does not exist"),
        (["analyze", str(tmp_path)], "is a directory"),
        (
            ["analyze", str(recording), "--gain", "-1"],
            "argument --gain: expected a finite gain > 0, got -1.0",
        ),
        (["replay", missing], "does not exist"),
        (["replay", str(tmp_path)], "is a directory"),
        (["replay", str(recording), "--out", str(recording)], "is the source itself"),
        (["check-config", missing], "settings file not found"),
        (["run", "--config", missing], "settings file not found"),
        (["demo", "--config", missing], "settings file not found"),
        (["calibrate", "--config", str(tmp_path)], "is a directory"),
        (["replay", str(recording), "--config", missing], "settings file not found"),
        (["status", "--config", missing], "settings file not found"),
    ]
    for argv, fragment in cases:
        assert cli.main(argv) == 2, argv
        err = capsys.readouterr().err
        assert fragment in err, (argv, err)
        assert len(err.strip().splitlines()) <= 2, (argv, err)
    assert calls == [], "nothing ran"
    assert cli.main(["analyze", str(recording)]) == 0, "an existing file reaches the analysis"
    assert cli.main(["replay", str(recording)]) == 0
    assert [name for name, _ in calls] == ["analyze", "replay"]


def test_operator_commands_read_only_the_control_socket_from_settings(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`teleop halt` works with a settings file whose other keys are invalid; a bad
    `[control] socket` is a configuration error (2); no daemon is a runtime failure (1)."""
    settings = tmp_path / "settings.toml"
    settings.write_text(
        f'[control]\nsocket = "{tmp_path}/teleop.sock"\n\n[mapping]\ngain = 99.0\n',
        encoding="utf-8",
    )
    assert cli.main(["halt", "--config", str(settings)]) == 1
    assert f"{tmp_path}/teleop.sock" in capsys.readouterr().err
    settings.write_text("[control]\nsocket = 5\n", encoding="utf-8")
    assert cli.main(["halt", "--config", str(settings)]) == 2
    assert "control.socket = 5: not a string" in capsys.readouterr().err
    settings.write_text('control = "here"\n', encoding="utf-8")
    assert cli.main(["halt", "--config", str(settings)]) == 2
    settings.write_text(f'[control]\nsocket = "/tmp/{"x" * 120}"\n', encoding="utf-8")
    assert cli.main(["halt", "--config", str(settings)]) == 2
    assert "longer than 107 bytes" in capsys.readouterr().err
    settings.write_bytes(b"\x00\xff binary")
    assert cli.main(["halt", "--config", str(settings)]) == 2
    assert "not UTF-8 text" in capsys.readouterr().err
