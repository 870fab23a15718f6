"""A key no part of the cell reads is a mistake (a typo in [valves.canopen] would silently switch off the
jaws' empty input): refused with the file, the key and the nearest known key."""

import pytest
import tomllib

from app import config
from app.cell.values import CycleConfig

SHIPPED = tomllib.loads(config.DEFAULT_PATH.read_text(encoding="utf-8"))


def _with(path: tuple[str, ...], key: str, value) -> dict:
    t = tomllib.loads(config.DEFAULT_PATH.read_text(encoding="utf-8"))
    d = t
    for p in path:
        d = d.setdefault(p, {})
    d[key] = value
    return t


@pytest.mark.parametrize("path, key, nearest", [
    (("valves", "canopen"), "gripper_closd", "valves.canopen.gripper_closed"),
    (("control",), "max_missed_deadline", "control.max_missed_deadlines"),
    (("layout", "belt"), "sped", "layout.belt.speed"),
    (("motion",), "retry", "motion.retries"),
    ((), "servce", "service"),
])
def test_a_misspelt_key_is_refused_naming_the_nearest_known_one(path, key, nearest):
    with pytest.raises(config.ConfigError) as e:
        config.parse(_with(path, key, 1), "cell.toml")
    msg = str(e.value)
    assert msg.startswith("cell.toml: key '") and ".".join((*path, key)) in msg and f"'{nearest}'" in msg


def test_the_shipped_file_and_its_optional_keys_are_accepted():
    config.parse(SHIPPED, "cell.toml")
    t = _with(("service",), "weights", "/var/lib/cuttage/models/detector.pt")
    t["camera"]["handeye"] = "handeye.yaml"
    config.parse(t, "cell.toml")


def test_the_cycles_timings_and_retries_are_read_from_motion():
    t = _with(("motion",), "push_s", 0.2)
    t["motion"]["retries"] = 0
    cc = CycleConfig.from_config(config.parse(t, "cell.toml"))
    assert cc.push_s == 0.2 and cc.retries == 0
    t["motion"]["retries"] = -1
    with pytest.raises(config.ConfigError, match="motion.retries"):
        CycleConfig.from_config(config.parse(t, "cell.toml"))


def test_a_sections_keys_types_and_defaults_come_from_its_dataclass():
    from app.cell.values import GripperConfig

    t = _with(("gripper",), "yaw_tolerance_deg", 95.0)
    with pytest.raises(config.ConfigError, match=r"gripper\.yaw_tolerance_deg.*below 90"):
        GripperConfig.from_config(config.parse(t, "cell.toml"))
    t["gripper"]["yaw_tolerance_deg"] = "wide"
    with pytest.raises(config.ConfigError, match="positive number"):
        GripperConfig.from_config(config.parse(t, "cell.toml"))
    del t["gripper"]  # no [gripper] at all: the dataclass's defaults
    assert GripperConfig.from_config(config.parse(t, "cell.toml")) == GripperConfig()
    t = _with(("motion",), "planner", "fastest")
    with pytest.raises(config.ConfigError, match="motion.planner.*one of"):
        CycleConfig.from_config(config.parse(t, "cell.toml"))
    # An optional key the shipped file leaves out is known by its field.
    t = _with(("panel",), "camera_fps", 2.0)
    config.parse(t, "cell.toml")
    known = config.known_keys()
    for table, specs in config.SECTIONS.items():
        for spec in specs:
            for t_name, keys in config.declared_keys(config._class(spec), table).items():
                assert keys <= known[t_name], (spec, keys - known[t_name])
