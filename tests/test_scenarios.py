"""Built-in scenarios load; a wrong TOML file names the key and the allowed values."""

import subprocess
import sys

import numpy as np
import pytest

from sim.layout import sample_layout
from sim.scenarios import BUILTIN, ScenarioError, load_scenario

PAPER = ["static4", "dynamic4", "dynamic8", "dynamic12", "crossing4", "crossing8", "crossing12",
         "room_static", "room_crossing", "room_toward"]


def test_all_paper_scenarios_exist_and_place_cleanly():
    for name in PAPER:
        scenario = load_scenario(name)
        rng = np.random.default_rng(0)
        for _ in range(20):
            layout = sample_layout(scenario, rng)
            assert layout.obstacle_xy.shape == (scenario.obstacles.count, 2)
            hx, hy = scenario.half_extent
            assert np.all(np.abs(layout.obstacle_xy[:, 0]) < hx) and np.all(np.abs(layout.obstacle_xy[:, 1]) < hy)
    assert BUILTIN["room_crossing"].arena_x_m == 9.5 and BUILTIN["room_crossing"].arena_y_m == 7.0
    assert BUILTIN["dynamic12"].obstacles.speed_max_mps == 0.4


def test_user_toml_scenario(tmp_path):
    path = tmp_path / "corridor.toml"
    path.write_text(
        """
description = "a corridor"
arena_x_m = 8.0
arena_y_m = 3.0
walls = [[-1.0, -1.5, -0.8, 0.0, 0.5]]
robot_start = [-3.5, 0.0, 0.0]
target = [3.5, 0.5]
[obstacles]
count = 3
motion = "crossing"
speed_max_mps = 0.3
"""
    )
    scenario = load_scenario(path)
    assert scenario.name == "corridor"
    assert scenario.obstacles.count == 3 and scenario.obstacles.motion == "crossing"
    assert scenario.walls == ((-1.0, -1.5, -0.8, 0.0, 0.5),)
    layout = sample_layout(scenario, np.random.default_rng(1))
    assert tuple(layout.robot_xy) == (-3.5, 0.0) and tuple(layout.target_xy) == (3.5, 0.5)


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("arena_x_m = 5\nspeed = 3\n", "speed: unknown key; allowed keys are"),
        ("[obstacles]\nmotion = 'zigzag'\n", "obstacles.motion: 'zigzag' is not one of the allowed values static, brownian"),
        ("[obstacles]\ncount = -2\n", "obstacles.count: expected an integer in [0, 64]"),
        ("arena_x_m = 'big'\n", "arena_x_m: expected a number"),
        ("robot_start = 'north'\n", "robot_start: 'north' is not one of the allowed values random, west_end"),
        ("target = [9.0, 0.0]\n", "target: position (9.0, 0.0) lies outside the arena"),
        ("walls = [[1, 1, 0, 2, 1]]\n", "walls[0]: need x_min < x_max"),
        ("this is = not toml [\n", "not valid TOML"),
    ],
)
def test_bad_toml_names_key_and_allowed_values(tmp_path, text, expected):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError) as err:
        load_scenario(path)
    assert expected in str(err.value)
    assert str(path) in str(err.value)


def test_unknown_name_lists_builtins():
    with pytest.raises(ScenarioError, match="not a built-in name .*static4"):
        load_scenario("nowhere")


def test_cli_prints_error_not_traceback(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[obstacles]\nmotion = 'zigzag'\n")
    proc = subprocess.run(
        [sys.executable, "-m", "robot.cli", "eval", "--scenario", str(path), "--episodes", "1"],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 2
    assert "obstacles.motion" in proc.stderr and "Traceback" not in proc.stderr


def test_cli_lists_scenarios():
    proc = subprocess.run([sys.executable, "-m", "robot.cli", "scenarios"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0
    for name in PAPER:
        assert name in proc.stdout
