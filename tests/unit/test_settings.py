"""Settings: validation, clear errors, and the shipped settings.toml."""

import tomllib
from copy import deepcopy
from pathlib import Path
from typing import Any

import pytest

from teleop.errors import ConfigError
from teleop.settings import Settings, load_settings, settings_from_dict, settings_to_toml

REPO = Path(__file__).resolve().parents[2]


def test_shipped_settings_file_is_the_defaults() -> None:
    """settings.toml at the top level validates and states exactly the built-in defaults."""
    assert load_settings(REPO / "settings.toml") == Settings()


def test_effective_settings_round_trip_through_toml() -> None:
    """The TOML that check-config prints reads back to the same settings."""
    settings = settings_from_dict(
        {"mapping": {"gain": 2.0}, "arms": {"left": {"host": "10.0.0.5"}}}
    )
    assert settings_from_dict(tomllib.loads(settings_to_toml(settings))) == settings


@pytest.mark.parametrize(
    ("data", "key", "fragment"),
    [
        ({"mapping": {"gain": -1}}, "mapping.gain", "greater than 0"),
        ({"mapping": {"mode": "sideways"}}, "mapping.mode", "'relative' or 'absolute'"),
        ({"mapping": {"gian": 1.5}}, "mapping.gian", "unknown key"),
        ({"safety": {"occlusion_timeout_s": "fast"}}, "safety.occlusion_timeout_s", "number"),
        ({"safety": {"halt_hold_s": float("nan")}}, "safety.halt_hold_s", "finite"),
        ({"arms": {"left": {"backend": "ros"}}}, "arms.left.backend", "'ur_rtde' or 'sim'"),
        ({"tracking": {"url": "http://x"}}, "tracking", "ws://"),
        ({"safety": {"grab_open_at": 0.9}}, "safety", "hysteresis"),
    ],
)
def test_invalid_settings_name_key_value_and_rule(
    data: dict[str, object], key: str, fragment: str
) -> None:
    """Each invalid value raises ConfigError naming the dotted key and what is allowed."""
    with pytest.raises(ConfigError) as info:
        settings_from_dict(data)
    message = str(info.value)
    assert key in message
    assert fragment in message


def test_both_arms_on_one_host_is_refused() -> None:
    """Two ur_rtde arms cannot share a controller address."""
    with pytest.raises(ConfigError, match="share the host"):
        settings_from_dict({"arms": {"right": {"host": "127.0.0.1"}}})


def test_bad_toml_and_missing_file(tmp_path: Path) -> None:
    """A syntax error and a missing file give ConfigError with the file name."""
    bad = tmp_path / "bad.toml"
    bad.write_text("[mapping\ngain = 1\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_settings(bad)
    with pytest.raises(ConfigError, match="not found"):
        load_settings(tmp_path / "missing.toml")


def test_settings_are_frozen() -> None:
    """Settings cannot be changed after they are built."""
    settings = Settings()
    with pytest.raises(Exception, match="frozen"):
        settings.mapping.gain = 3.0


def test_arm_table_without_host_uses_that_arms_default(tmp_path: Path) -> None:
    """`[arms.left]` with only `servo_rate_hz` is valid: each arm's host defaults per arm."""
    path = tmp_path / "partial.toml"
    path.write_text("[arms.left]\nservo_rate_hz = 400\n", encoding="utf-8")
    settings = load_settings(path)
    assert settings.arms.left.servo_rate_hz == 400.0
    assert settings.arms.left.host == "127.0.0.1"
    assert settings.arms.right.host == "127.0.0.2"
    only_right = settings_from_dict({"arms": {"right": {"backend": "sim"}, "left": {}}})
    assert (only_right.arms.left.host, only_right.arms.right.host) == ("127.0.0.1", "127.0.0.2")


def _leaf_paths(data: dict[str, Any], prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    paths: list[tuple[str, ...]] = []
    for key, value in data.items():
        path = (*prefix, key)
        paths.append(path)
        if isinstance(value, dict):
            paths.extend(_leaf_paths(value, path))
    return paths


def _without(data: dict[str, Any], path: tuple[str, ...]) -> dict[str, Any]:
    copy = deepcopy(data)
    table = copy
    for key in path[:-1]:
        table = table[key]
    del table[path[-1]]
    return copy


def test_every_key_and_table_of_the_shipped_file_is_optional() -> None:
    """Dropping any one key or table of settings.toml leaves valid settings equal to the defaults
    (the file states the defaults, and it says every key is optional)."""
    data = tomllib.loads((REPO / "settings.toml").read_text(encoding="utf-8"))
    paths = _leaf_paths(data)
    assert ("arms", "left", "host") in paths
    for path in paths:
        assert settings_from_dict(_without(data, path)) == Settings(), ".".join(path)
