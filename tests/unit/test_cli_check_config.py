"""`teleop check-config FILE` on any bytes: exit 0 with the settings, or exit 2 and one clear
message on stderr; never a traceback."""

from __future__ import annotations

import contextlib
import io
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from teleop import cli

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def workdir() -> Iterator[Path]:
    with tempfile.TemporaryDirectory(prefix="tcfg-") as tmp:
        yield Path(tmp)


def check_config(path: Path) -> tuple[int, str, str]:
    """Exit code, stdout and stderr of `teleop check-config path`, in this process."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main(["check-config", str(path)])
    return code, out.getvalue(), err.getvalue()


def _assert_clear(code: int, out: str, err: str, path: Path) -> None:
    assert code in (0, 2), (code, err)
    assert "Traceback" not in err
    if code == 0:
        assert out.startswith(f"# {path}: valid")
        assert err == ""
        return
    assert out == "", "nothing printed as if the file were valid"
    first, *rest = err.splitlines()
    assert first.startswith(f"teleop: error: {path}: "), err
    # invalid values are listed one per line under the first; nothing else spans lines
    assert all(line.startswith("  ") for line in rest), err


toml_ish = st.lists(
    st.sampled_from(
        [
            "[mapping]\n",
            "[arms.left]\n",
            "[[x]]\n",
            "gain = 2.0\n",
            "servo_rate_hz = 400\n",
            'host = "127.0.0.9"\n',
            "a = [[[[1]]]]\n",
            "b = { c = { d = 1 } }\n",
            '"quoted key" = "\\u0000"\n',
            "x = 1979-05-27T07:32:00Z\n",
            "nan = nan\n",
            "= 1\n",
            "[\n",
        ]
    ),
    max_size=8,
).map(lambda parts: "".join(parts).encode())


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.binary(max_size=300) | toml_ish | st.text(max_size=200).map(str.encode))
@example(data=b"\xff\xfe\x00binary")
@example(data=b"[mapping]\ngain = 1.5\n\xc3(")
@example(data=b"a = " + b"[" * 5000)
@example(data=b"a = " + b"{ b = " * 3000)
@example(data=b"[arms.left]\nservo_rate_hz = 400\n")
@example(data=b"")
def test_check_config_on_any_bytes_is_ok_or_one_clear_error(workdir: Path, data: bytes) -> None:
    """Any file content: valid settings (0), or exit 2 with a message naming the file."""
    path = workdir / "fuzz.toml"
    path.write_bytes(data)
    _assert_clear(*check_config(path), path)


@pytest.mark.parametrize(
    ("data", "fragment"),
    [
        (b"\xff\xfe\x00binary", "not UTF-8 text (byte 0xff at offset 0)"),
        (b"[mapping]\ngain = 1.5\n\xc3(", "not UTF-8 text (byte 0xc3 at offset 21)"),
        (b"a = " + b"[" * 5000, "not valid TOML"),
        (b"x" * (cli.MAX_SETTINGS_BYTES + 1), "larger than 1048576 bytes"),
        (b"[mapping]\ngain = 50.0\n", "mapping.gain = 50.0"),
    ],
    ids=["binary", "utf8-middle", "deep", "huge", "invalid-value"],
)
def test_check_config_errors_are_one_line(workdir: Path, data: bytes, fragment: str) -> None:
    """Binary, non-UTF-8, absurdly nested or huge files each give one line and exit 2."""
    path = workdir / "bad.toml"
    path.write_bytes(data)
    code, out, err = check_config(path)
    assert code == 2
    assert fragment in err
    assert len(err.splitlines()) <= 2
    _assert_clear(code, out, err, path)


def test_check_config_partial_arm_table_is_valid(workdir: Path) -> None:
    """`[arms.left]` with only `servo_rate_hz` is valid (hosts default per arm)."""
    path = workdir / "partial.toml"
    path.write_text("[arms.left]\nservo_rate_hz = 400\n", encoding="utf-8")
    code, out, err = check_config(path)
    assert (code, err) == (0, "")
    assert 'host = "127.0.0.1"' in out and 'host = "127.0.0.2"' in out


def test_check_config_of_a_directory_or_special_file(workdir: Path) -> None:
    """A directory is refused; /dev/null (a character device) reads as an empty file."""
    code, _, err = check_config(workdir)
    assert code == 2 and "is a directory" in err
    if os.path.exists("/dev/null"):
        code, out, err = check_config(Path("/dev/null"))
        assert code == 0 and err == ""


def test_shipped_settings_pass(workdir: Path) -> None:
    """The repository's settings.toml passes."""
    code, _, err = check_config(REPO / "settings.toml")
    assert (code, err) == (0, "")
