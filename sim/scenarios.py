"""Named scenarios of the paper, and user scenarios from TOML files.

A scenario is plain data: arena, walls, obstacles and how they move, where the robot and the target start.
The built-ins reproduce the paper's worlds (Tables 2 and 4, sections 6.1 and 6.6). A user's TOML file has the
same keys; a wrong file raises `ScenarioError` whose message names the key and the allowed values, so the CLI
can print it instead of a traceback.
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

MOTION_MODELS = ("static", "brownian", "crossing", "ped_standing", "ped_crossing", "ped_toward")
ROBOT_STARTS = ("random", "west_end")
TARGETS = ("random", "east_end", "ahead")


class ScenarioError(ValueError):
    """A scenario file or name that cannot be used; the message says which key and what is allowed."""


@dataclass(frozen=True)
class Obstacles:
    """The moving (or standing) things: cylinders in the small arena, pedestrians in the room."""

    count: int = 0
    radius_m: float = 0.05
    height_m: float = 0.24
    motion: str = "static"
    speed_min_mps: float = 0.0
    speed_max_mps: float = 0.4
    brownian_sigma: float = 0.6
    """Brownian: standard deviation of the velocity change per sqrt(second), m/s/sqrt(s)."""
    crossing_amplitude_m: float = 1.2
    """Crossing: how far either side of the robot-target line an obstacle turns back."""
    moving_fraction: float = 1.0
    """Pedestrian scenarios: the share of pedestrians that walk; the rest stand beside the path."""


@dataclass(frozen=True)
class Scenario:
    """Everything that defines one family of episodes. Every episode draws a new layout from its seed."""

    name: str
    description: str = ""
    arena_x_m: float = 5.0
    arena_y_m: float = 5.0
    wall_height_m: float = 0.5
    walls: tuple[tuple[float, float, float, float, float], ...] = ()
    """Extra axis-aligned wall boxes inside the arena: (x_min, y_min, x_max, y_max, height)."""
    obstacles: Obstacles = field(default_factory=Obstacles)
    robot_start: str | tuple[float, float, float] = "random"
    target: str | tuple[float, float] = "random"
    min_start_target_m: float = 1.0
    """Random layouts: the least centre distance between robot start and target."""
    pedestrian: bool = False
    """Draw obstacles as pedestrians (for the camera and the dashboard); physics is the same."""

    @property
    def half_extent(self) -> tuple[float, float]:
        return self.arena_x_m / 2.0, self.arena_y_m / 2.0


def _small_arena(name: str, count: int, motion: str, description: str) -> Scenario:
    return Scenario(
        name=name,
        description=description,
        obstacles=Obstacles(count=count, radius_m=0.05, height_m=0.24, motion=motion, speed_max_mps=0.4),
    )


def _room(name: str, motion: str, moving_fraction: float, description: str) -> Scenario:
    return Scenario(
        name=name,
        description=description,
        arena_x_m=9.5,
        arena_y_m=7.0,
        wall_height_m=2.5,
        obstacles=Obstacles(
            count=5,
            radius_m=0.2,
            height_m=1.7,
            motion=motion,
            speed_min_mps=1.0,
            speed_max_mps=1.4,
            moving_fraction=moving_fraction,
        ),
        robot_start="west_end",
        target="east_end",
        pedestrian=True,
    )


BUILTIN: dict[str, Scenario] = {
    s.name: s
    for s in [
        _small_arena("empty", 0, "static", "5 x 5 m arena, no obstacles (learning tests, curriculum start)"),
        dataclasses.replace(
            _small_arena("easy_ahead", 0, "static", "5 x 5 m, no obstacles, target 0.8-2 m ahead in view (learning test)"),
            target="ahead",
            min_start_target_m=0.5,
        ),
        _small_arena("static4", 4, "static", "5 x 5 m, 4 static cylinders, random target (paper Table 2)"),
        _small_arena("dynamic4", 4, "brownian", "5 x 5 m, 4 Brownian cylinders <= 0.4 m/s (paper Table 4)"),
        _small_arena("dynamic8", 8, "brownian", "5 x 5 m, 8 Brownian cylinders <= 0.4 m/s (paper Table 4)"),
        _small_arena("dynamic12", 12, "brownian", "5 x 5 m, 12 Brownian cylinders <= 0.4 m/s (paper Table 4)"),
        _small_arena("crossing4", 4, "crossing", "5 x 5 m, 4 cylinders crossing the robot-target line"),
        _small_arena("crossing8", 8, "crossing", "5 x 5 m, 8 cylinders crossing the robot-target line"),
        _small_arena("crossing12", 12, "crossing", "5 x 5 m, 12 cylinders crossing the robot-target line"),
        _room("room_static", "ped_standing", 0.0, "9.5 x 7 m room, 5 pedestrians standing on the path (paper 6.6a)"),
        _room("room_crossing", "ped_crossing", 0.6, "9.5 x 7 m room, 5 pedestrians, some crossing the path (6.6b)"),
        _room("room_toward", "ped_toward", 0.6, "9.5 x 7 m room, 5 pedestrians, some walking toward the target (6.6c)"),
    ]
}

SCENARIO_KEYS = {f.name for f in dataclasses.fields(Scenario)}
OBSTACLE_KEYS = {f.name for f in dataclasses.fields(Obstacles)}


def _check_number(where: str, value: Any, low: float, high: float) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ScenarioError(f"{where}: expected a number in [{low}, {high}], got {value!r}")
    if not low <= float(value) <= high:
        raise ScenarioError(f"{where}: {value} is outside the allowed range [{low}, {high}]")
    return float(value)


def _check_choice(where: str, value: Any, allowed: tuple[str, ...]) -> str:
    if value not in allowed:
        raise ScenarioError(f"{where}: {value!r} is not one of the allowed values {', '.join(allowed)}")
    return value


def _parse_obstacles(raw: Any) -> Obstacles:
    if not isinstance(raw, dict):
        raise ScenarioError("obstacles: expected a table ([obstacles]) with keys " + ", ".join(sorted(OBSTACLE_KEYS)))
    unknown = set(raw) - OBSTACLE_KEYS
    if unknown:
        raise ScenarioError(
            f"obstacles.{sorted(unknown)[0]}: unknown key; allowed keys are {', '.join(sorted(OBSTACLE_KEYS))}"
        )
    values: dict[str, Any] = {}
    if "count" in raw:
        count = raw["count"]
        if isinstance(count, bool) or not isinstance(count, int) or not 0 <= count <= 64:
            raise ScenarioError(f"obstacles.count: expected an integer in [0, 64], got {count!r}")
        values["count"] = count
    if "motion" in raw:
        values["motion"] = _check_choice("obstacles.motion", raw["motion"], MOTION_MODELS)
    ranges = {
        "radius_m": (0.01, 1.0),
        "height_m": (0.01, 3.0),
        "speed_min_mps": (0.0, 3.0),
        "speed_max_mps": (0.0, 3.0),
        "brownian_sigma": (0.0, 10.0),
        "crossing_amplitude_m": (0.1, 10.0),
        "moving_fraction": (0.0, 1.0),
    }
    for key, (low, high) in ranges.items():
        if key in raw:
            values[key] = _check_number(f"obstacles.{key}", raw[key], low, high)
    obstacles = Obstacles(**values)
    if obstacles.speed_min_mps > obstacles.speed_max_mps:
        raise ScenarioError("obstacles.speed_min_mps: must not exceed obstacles.speed_max_mps")
    return obstacles


def _parse_pose(where: str, value: Any, allowed: tuple[str, ...], length: int) -> str | tuple[float, ...]:
    if isinstance(value, str):
        return _check_choice(where, value, allowed)
    if isinstance(value, list) and len(value) == length:
        return tuple(_check_number(f"{where}[{i}]", v, -100.0, 100.0) for i, v in enumerate(value))
    raise ScenarioError(f"{where}: expected one of {', '.join(allowed)} or a list of {length} numbers, got {value!r}")


def scenario_from_dict(raw: dict[str, Any], default_name: str) -> Scenario:
    """Build and validate a scenario from a parsed TOML table."""
    unknown = set(raw) - SCENARIO_KEYS
    if unknown:
        raise ScenarioError(f"{sorted(unknown)[0]}: unknown key; allowed keys are {', '.join(sorted(SCENARIO_KEYS))}")
    values: dict[str, Any] = {"name": default_name}
    if "name" in raw:
        if not isinstance(raw["name"], str) or not raw["name"]:
            raise ScenarioError(f"name: expected a non-empty string, got {raw['name']!r}")
        values["name"] = raw["name"]
    if "description" in raw:
        values["description"] = str(raw["description"])
    for key, (low, high) in {
        "arena_x_m": (1.0, 50.0),
        "arena_y_m": (1.0, 50.0),
        "wall_height_m": (0.05, 10.0),
        "min_start_target_m": (0.3, 50.0),
    }.items():
        if key in raw:
            values[key] = _check_number(key, raw[key], low, high)
    if "pedestrian" in raw:
        if not isinstance(raw["pedestrian"], bool):
            raise ScenarioError(f"pedestrian: expected true or false, got {raw['pedestrian']!r}")
        values["pedestrian"] = raw["pedestrian"]
    if "walls" in raw:
        walls = raw["walls"]
        if not isinstance(walls, list):
            raise ScenarioError("walls: expected a list of [x_min, y_min, x_max, y_max, height]")
        parsed = []
        for i, wall in enumerate(walls):
            if not isinstance(wall, list) or len(wall) != 5:
                raise ScenarioError(f"walls[{i}]: expected [x_min, y_min, x_max, y_max, height], got {wall!r}")
            x0, y0, x1, y1, h = (_check_number(f"walls[{i}][{j}]", v, -100.0, 100.0) for j, v in enumerate(wall))
            if x1 <= x0 or y1 <= y0 or h <= 0:
                raise ScenarioError(f"walls[{i}]: need x_min < x_max, y_min < y_max and height > 0, got {wall!r}")
            parsed.append((x0, y0, x1, y1, h))
        values["walls"] = tuple(parsed)
    if "obstacles" in raw:
        values["obstacles"] = _parse_obstacles(raw["obstacles"])
    if "robot_start" in raw:
        values["robot_start"] = _parse_pose("robot_start", raw["robot_start"], ROBOT_STARTS, 3)
    if "target" in raw:
        values["target"] = _parse_pose("target", raw["target"], TARGETS, 2)
    scenario = Scenario(**values)
    hx, hy = scenario.half_extent
    for key in ("robot_start", "target"):
        pose = getattr(scenario, key)
        if not isinstance(pose, str) and (abs(pose[0]) > hx or abs(pose[1]) > hy):
            raise ScenarioError(f"{key}: position {pose[:2]} lies outside the arena (+-{hx}, +-{hy})")
    return scenario


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A built-in scenario by name, or a scenario from a TOML file."""
    text = str(name_or_path)
    if text in BUILTIN:
        return BUILTIN[text]
    path = Path(text)
    if path.suffix != ".toml":
        raise ScenarioError(
            f"scenario {text!r}: not a built-in name ({', '.join(BUILTIN)}) and not a .toml file"
        )
    if not path.is_file():
        raise ScenarioError(f"scenario file {path}: no such file")
    try:
        raw = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"scenario file {path}: not valid TOML ({exc})") from exc
    try:
        return scenario_from_dict(raw, default_name=path.stem)
    except ScenarioError as exc:
        raise ScenarioError(f"scenario file {path}: {exc}") from exc
