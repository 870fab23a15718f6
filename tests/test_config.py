"""A bad configuration fails at start with the file, the key and what was expected."""

from pathlib import Path

import pytest

from app import config


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "cell.toml"
    p.write_text(text, encoding="utf-8")
    return p


def shipped() -> str:
    return config.DEFAULT_PATH.read_text(encoding="utf-8")


def test_shipped_defaults_are_the_design_defaults(cfg):
    assert cfg.arm.max_velocity.tolist() == [1.5, 1.5, 1.5, 3.0, 3.0, 3.0]
    assert cfg.arm.max_acceleration.tolist() == [6.0, 6.0, 6.0, 12.0, 12.0, 12.0]
    assert cfg.arm.max_tcp_speed == 0.5
    assert (cfg.tray.rows, cfg.tray.cols, cfg.tray.pitch) == (4, 8, 0.060)
    assert cfg.belt.height == cfg.tray.origin[2] == 0.200
    assert cfg.insertion.depth_range == (0.025, 0.030)


@pytest.mark.parametrize(
    ("old", "new", "key", "expected"),
    [
        ("max_tcp_speed = 0.5", "max_tcp_speed = -1", "arm.max_tcp_speed", "positive"),
        ("max_tcp_speed = 0.5", 'max_tcp_speed = "fast"', "arm.max_tcp_speed", "positive"),
        ("rows = 4", "rows = 0", "layout.tray.rows", "integer"),
        ("pitch = 0.060", "", "layout.tray.pitch", "missing"),
        ("[0.0, 0.272, 0.0, 0.0],", "[0.0, 0.272, 0.0],", "arm.mdh[2]", "4 numbers"),
        ("max_velocity = [1.5, 1.5, 1.5, 3.0, 3.0, 3.0]", "max_velocity = [1.5, 1.5]", "arm.max_velocity", "6"),
        ("depth = 0.0275", "depth = 0.04", "insertion.depth", "within"),
        ("inclination_deg = 90.0", "inclination_deg = 45.0", "insertion.inclination_deg", "within"),
        ("pick_x = [0.08, 0.28]", "pick_x = [0.28, 0.08]", "layout.belt.pick_x", "low < high"),
    ],
)
def test_bad_value_names_file_key_and_expectation(tmp_path, old, new, key, expected):
    assert old in shipped()
    p = write(tmp_path, shipped().replace(old, new, 1))
    with pytest.raises(config.ConfigError) as e:
        config.load(p)
    assert e.value.key == key
    assert str(p) in str(e.value) and expected in str(e.value)


def test_unparsable_and_missing_files(tmp_path):
    with pytest.raises(config.ConfigError, match="valid TOML"):
        config.load(write(tmp_path, "[arm\nname = 1"))
    with pytest.raises(config.ConfigError, match="readable"):
        config.load(tmp_path / "nope.toml")
