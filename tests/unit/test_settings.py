"""Settings: validation, clear errors, and the shipped settings.toml."""

from pathlib import Path

import pytest

from teleop.errors import ConfigError
from teleop.settings import Settings, load_settings, settings_from_dict, settings_to_toml

REPO = Path(__file__).resolve().parents[2]


def test_shipped_settings_file_is_the_defaults() -> None:
    """settings.toml at the top level validates and states exactly the built-in defaults."""
    assert load_settings(REPO / "settings.toml") == Settings()


def test_effective_settings_round_trip_through_toml() -> None:
    """The TOML that check-config prints reads back to the same settings."""
    import tomllib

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
