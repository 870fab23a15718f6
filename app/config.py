"""The cell configuration: one TOML file, read once at start into frozen values.

A bad file fails at start with the file, the key and what was expected (ConfigError), never later.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from app.errors import CellError

T = TypeVar("T")

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - the Jetson's Python 3.10
    import tomli as tomllib

DEFAULT_PATH = Path(__file__).with_name("cell.toml")


class ConfigError(CellError, ValueError):
    """A configuration file that cannot be used; says which file, which key and what was expected."""

    def __init__(self, path: Path | str, key: str, expected: str, got: Any = None) -> None:
        self.path, self.key, self.expected = str(path), key, expected
        got_s = "" if got is None else f", got {got!r}"
        super().__init__(f"{path}: key '{key}': expected {expected}{got_s}")


@dataclass(frozen=True)
class ArmConfig:
    name: str
    mdh: np.ndarray  # (6, 4): alpha_{i-1} rad, a_{i-1} m, d_i m, theta offset rad
    joint_min: np.ndarray
    joint_max: np.ndarray
    max_velocity: np.ndarray
    max_acceleration: np.ndarray
    max_jerk: np.ndarray
    max_tcp_speed: float
    ik_weights: np.ndarray
    home: np.ndarray


@dataclass(frozen=True)
class ToolConfig:
    xyz: np.ndarray
    rpy: np.ndarray


@dataclass(frozen=True)
class BeltConfig:
    height: float
    pick_x: tuple[float, float]
    pick_y: tuple[float, float]
    speed: float
    ramp_s: float = 0.2  # s from standing to full speed and back, when its valve switches


@dataclass(frozen=True)
class TrayConfig:
    origin: np.ndarray
    yaw: float
    rows: int
    cols: int
    pitch: float
    size: np.ndarray


@dataclass(frozen=True)
class InsertionConfig:
    depth: float
    depth_range: tuple[float, float]
    inclination: float
    inclination_range: tuple[float, float]
    grip_to_stem_end: float
    push_stroke: float  # m the push cylinder drives the jaws along the stem, from the arm's insertion pose


@dataclass(frozen=True)
class CellConfig:
    path: str
    arm: ArmConfig
    tool: ToolConfig
    belt: BeltConfig
    tray: TrayConfig
    insertion: InsertionConfig
    # The whole parsed file: subsystems read their own sections through `section(name)`.
    tables: dict[str, Any] = field(default_factory=dict, repr=False)

    def section(self, name: str) -> Reader:
        """A Reader over the top-level table `name` ([bus], [detector], …) that names keys in errors."""
        return Reader(self.path, self.tables, "").section(name)

    def with_keys(self, table: str, **values: Any) -> CellConfig:
        """This configuration with keys of the top-level table `table` set (a command line's override); the
        sections read from dataclasses read and check them as they would the file's."""
        return dataclasses.replace(self, tables={**self.tables, table: {**self.tables.get(table, {}), **values}})


class Reader:
    """Typed access to a parsed TOML table that names the dotted key in every error."""

    def __init__(self, path: Path | str, table: dict[str, Any], prefix: str = "") -> None:
        self.path, self.table, self.prefix = path, table, prefix

    def _key(self, key: str) -> str:
        return f"{self.prefix}{key}"

    def _get(self, key: str, expected: str) -> Any:
        if key not in self.table:
            raise ConfigError(self.path, self._key(key), f"{expected} (missing)")
        return self.table[key]

    def has(self, key: str) -> bool:
        return key in self.table

    def boolean(self, key: str) -> bool:
        v = self._get(key, "true or false")
        if not isinstance(v, bool):
            raise ConfigError(self.path, self._key(key), "true or false", v)
        return v

    def section(self, key: str) -> Reader:
        value = self._get(key, "a table")
        if not isinstance(value, dict):
            raise ConfigError(self.path, self._key(key), "a table", value)
        return Reader(self.path, value, f"{self._key(key)}.")

    def number(self, key: str, *, positive: bool = False, nonneg: bool = False) -> float:
        what = "a positive number" if positive else "a non-negative number" if nonneg else "a number"
        v = self._get(key, what)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError(self.path, self._key(key), what, v)
        if (positive and v <= 0) or (nonneg and v < 0):
            raise ConfigError(self.path, self._key(key), what, v)
        return float(v)

    def integer(self, key: str, *, minimum: int = 1) -> int:
        v = self._get(key, f"an integer ≥ {minimum}")
        if isinstance(v, bool) or not isinstance(v, int) or v < minimum:
            raise ConfigError(self.path, self._key(key), f"an integer ≥ {minimum}", v)
        return v

    def string(self, key: str) -> str:
        v = self._get(key, "a string")
        if not isinstance(v, str):
            raise ConfigError(self.path, self._key(key), "a string", v)
        return v

    def vector(self, key: str, n: int, *, positive: bool = False) -> np.ndarray:
        what = f"a list of {n} {'positive ' if positive else ''}numbers"
        v = self._get(key, what)
        ok = isinstance(v, list) and len(v) == n and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v
        )
        if not ok or (positive and min(v) <= 0):
            raise ConfigError(self.path, self._key(key), what, v)
        return np.array(v, dtype=float)

    def interval(self, key: str) -> tuple[float, float]:
        lo, hi = self.vector(key, 2)
        if not lo < hi:
            raise ConfigError(self.path, self._key(key), "[low, high] with low < high", [lo, hi])
        return float(lo), float(hi)

    def matrix(self, key: str, rows: int, cols: int) -> np.ndarray:
        what = f"{rows} rows of {cols} numbers"
        v = self._get(key, what)
        if not isinstance(v, list) or len(v) != rows:
            raise ConfigError(self.path, self._key(key), what, v)
        for i, row in enumerate(v):
            if not isinstance(row, list) or len(row) != cols or not all(
                isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in row
            ):
                raise ConfigError(self.path, f"{self._key(key)}[{i}]", f"a row of {cols} numbers", row)
        return np.array(v, dtype=float)


def _arm(r: Reader) -> ArmConfig:
    mdh = r.matrix("mdh", 6, 4)
    mdh[:, 0] = np.radians(mdh[:, 0])
    mdh[:, 3] = np.radians(mdh[:, 3])
    lo = np.radians(r.vector("joint_min_deg", 6))
    hi = np.radians(r.vector("joint_max_deg", 6))
    bad = np.flatnonzero(lo >= hi)
    if bad.size:
        raise ConfigError(r.path, f"{r.prefix}joint_min_deg", f"each below joint_max_deg (joint {bad[0] + 1})")
    home = r.vector("home", 6)
    out = np.flatnonzero((home < lo) | (home > hi))
    if out.size:
        raise ConfigError(r.path, f"{r.prefix}home", f"inside the joint ranges (joint {out[0] + 1})", home.tolist())
    return ArmConfig(
        name=r.string("name"),
        mdh=mdh,
        joint_min=lo,
        joint_max=hi,
        max_velocity=r.vector("max_velocity", 6, positive=True),
        max_acceleration=r.vector("max_acceleration", 6, positive=True),
        max_jerk=r.vector("max_jerk", 6, positive=True),
        max_tcp_speed=r.number("max_tcp_speed", positive=True),
        ik_weights=r.vector("ik_weights", 6, positive=True),
        home=home,
    )


# Keys the cell reads that the shipped file leaves out (commented there): the rest of the schema is the
# shipped file itself, so a key it does not name, a typo among them, is refused rather than ignored.


def _schema(table: dict[str, Any], prefix: str = "") -> dict[str, set[str]]:
    out: dict[str, set[str]] = {prefix: set()}
    for k, v in table.items():
        out[prefix].add(k)
        if isinstance(v, dict):
            out.update(_schema(v, f"{prefix}.{k}" if prefix else k))
    return out


_KNOWN: dict[str, set[str]] | None = None


def known_keys() -> dict[str, set[str]]:
    """Per table (dotted, "" for the top level), the keys a cell configuration may have."""
    global _KNOWN
    if _KNOWN is None:
        known = _schema(tomllib.loads(DEFAULT_PATH.read_text(encoding="utf-8")))
        for table, specs in SECTIONS.items():
            for spec in specs:
                for t, keys in declared_keys(_class(spec), table).items():
                    known.setdefault(t, set()).update(keys)
                    known[""].add(t.split(".")[0])
        _KNOWN = known
    return _KNOWN


def check_keys(table: dict[str, Any], path: Path | str, prefix: str = "") -> None:
    """ConfigError for the first key no part of the cell reads, naming the nearest known one."""
    import difflib

    known = known_keys().get(prefix)
    if known is None:
        return
    for k, v in table.items():
        key = f"{prefix}.{k}" if prefix else k
        if k not in known:
            near = difflib.get_close_matches(k, sorted(known), n=1, cutoff=0.5)
            hint = f"; did you mean '{(prefix + '.') if prefix else ''}{near[0]}'?" if near else ""
            where = f"[{prefix}]" if prefix else "the top level"
            raise ConfigError(path, key, f"a key the cell reads (no part of it reads this one in {where}{hint})")
        if isinstance(v, dict):
            check_keys(v, path, key)


def parse(table: dict[str, Any], path: Path | str = "<memory>", strict: bool = True) -> CellConfig:
    """Validate a parsed TOML table into a CellConfig; `strict`: refuse keys no part of the cell reads."""
    if strict:
        check_keys(table, path)
    r = Reader(path, table)
    tool = r.section("tool")
    layout = r.section("layout")
    belt = layout.section("belt")
    tray = layout.section("tray")
    ins = r.section("insertion")
    incl = ins.interval("inclination_range_deg")
    if not (0 < incl[0] and incl[1] <= 90):
        raise ConfigError(path, "insertion.inclination_range_deg", "degrees within (0, 90]", list(incl))
    inclination = ins.number("inclination_deg", positive=True)
    if not incl[0] <= inclination <= incl[1]:
        raise ConfigError(path, "insertion.inclination_deg", f"within {list(incl)}", inclination)
    depth_range = ins.interval("depth_range")
    depth = ins.number("depth", positive=True)
    if not depth_range[0] <= depth <= depth_range[1]:
        raise ConfigError(path, "insertion.depth", f"within {list(depth_range)}", depth)
    return CellConfig(
        tables=table,
        path=str(path),
        arm=_arm(r.section("arm")),
        tool=ToolConfig(xyz=tool.vector("xyz", 3), rpy=tool.vector("rpy", 3)),
        belt=BeltConfig(
            height=belt.number("height"),
            pick_x=belt.interval("pick_x"),
            pick_y=belt.interval("pick_y"),
            speed=belt.number("speed", nonneg=True),
            ramp_s=belt.number("ramp_s", nonneg=True) if belt.has("ramp_s") else BeltConfig.ramp_s,
        ),
        tray=TrayConfig(
            origin=tray.vector("origin", 3),
            yaw=tray.number("yaw"),
            rows=tray.integer("rows"),
            cols=tray.integer("cols"),
            pitch=tray.number("pitch", positive=True),
            size=tray.vector("size", 3, positive=True),
        ),
        insertion=InsertionConfig(
            depth=depth,
            depth_range=depth_range,
            inclination=math.radians(inclination),
            inclination_range=(math.radians(incl[0]), math.radians(incl[1])),
            grip_to_stem_end=ins.number("grip_to_stem_end", positive=True),
            push_stroke=ins.number("push_stroke", nonneg=True),
        ),
    )


def load(path: Path | str | None = None, strict: bool = True) -> CellConfig:
    """Read and validate a cell configuration file (the shipped defaults when path is None); not `strict`: a
    key no part of this version reads is let pass (a recording made by another version)."""
    p = Path(path) if path is not None else DEFAULT_PATH
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError(p, "<file>", "a readable TOML file", e.strerror) from None
    except UnicodeDecodeError as e:
        raise ConfigError(p, "<file>", f"UTF-8 text (byte {e.start} is not)") from None
    try:
        table = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(p, "<file>", f"valid TOML ({e})") from None
    except RecursionError:
        raise ConfigError(p, "<file>", "TOML nested no deeper than a cell configuration is") from None
    return parse(table, p, strict)


# ---- sections read from dataclasses ---------------------------------------------------------------------------

def toml(key: str | None = None, table: str | None = None, **checks: Any) -> dict[str, Any]:
    """A section dataclass's field metadata: read from `key` (the field's own name by default) of its section's table
    (or of `table`). checks: positive, nonneg, minimum (integers), share (0 to 1), deg (degrees in the file, radians
    in the field), below (a number it must stay under), choices (the strings it may be; the field's enum)."""
    return {"toml": (key, table, checks)}


# The tables read from dataclasses: the known keys of a table are the shipped file's and its dataclasses' toml()
# fields (an optional key the shipped file leaves out is known by its field, not by a list kept by hand).
SECTIONS: dict[str, tuple[str, ...]] = {
    "motion": ("app.cell.values:CycleConfig",),
    "gripper": ("app.cell.values:GripperConfig",),
    "control": ("app.control.settings:ControlSettings",),
    "bus": ("app.control.settings:BusSettings",),
    "service": ("app.service.settings:ServiceSettings",),
    "panel": ("app.panel.settings:PanelSettings",),
}


def _class(spec: str) -> type:
    import importlib

    module, name = spec.split(":")
    return getattr(importlib.import_module(module), name)


def declared_keys(cls: type, table: str) -> dict[str, set[str]]:
    """Per table (dotted), the keys cls's toml() fields read; `table` is cls's own."""
    out: dict[str, set[str]] = {}
    for f in dataclasses.fields(cls):
        if "toml" in f.metadata:
            key, other, _ = f.metadata["toml"]
            out.setdefault(other or table, set()).add(key or f.name)
    return out


def read_section(cls: type[T], cfg: CellConfig, table: str) -> T:
    """cls from [table]: each toml() field from its key where the table has it, else the field's default; read as
    the default's type says (true/false, an integer, a number, a string of the choices, an enum of them)."""
    if table not in cfg.tables:
        return cls()
    r = cfg.section(table)
    kw: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if "toml" not in f.metadata:
            continue
        key, _, checks = f.metadata["toml"]
        key = key or f.name
        if not r.has(key):
            continue
        kw[f.name] = _read_value(r, key, f.default, checks)
    return cls(**kw)


def _read_value(r: Reader, key: str, default: Any, checks: dict[str, Any]) -> Any:
    full = f"{r.prefix}{key}"
    if isinstance(default, bool):
        return r.boolean(key)
    if isinstance(default, enum.Enum) or "choices" in checks:
        choices = checks.get("choices") or tuple(m.value for m in type(default))
        v = r.string(key)
        if v not in choices:
            raise ConfigError(r.path, full, f"one of {', '.join(choices)}", v)
        return type(default)(v) if isinstance(default, enum.Enum) else v
    if isinstance(default, int):
        return r.integer(key, minimum=checks.get("minimum", 1))
    v = r.number(key, positive=checks.get("positive", False), nonneg=checks.get("nonneg", False) or
                 checks.get("share", False))
    if checks.get("share") and v > 1:
        raise ConfigError(r.path, full, checks.get("what", "a share, 0 to 1"), v)
    if "below" in checks and v >= checks["below"]:
        raise ConfigError(r.path, full, f"below {checks['below']:g}", v)
    return math.radians(v) if checks.get("deg") else v
