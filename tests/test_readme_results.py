"""The README's result tables against the evaluation JSON files they were printed from.

A new policy shipped with fresh `docs/results/` but a stale README (or the reverse) would claim figures no
file backs; these checks fail then. They also re-derive each file's rates and intervals from its episode
outcomes, so a hand-edited figure in a JSON does not pass either.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from policy.evaluation import RESULT_TABLE_HEADER, result_row, wilson_interval
from robot.cli import PAPER_SCENARIOS

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
TABLES = {"shipped": 500, "scripted": 100}
"""docs/results folders printed whole into the README by `sanav eval-all --out`, and their episodes per row
(issue 4 asks 500 for the shipped policy)."""


def _summary(folder: str, scenario: str) -> dict:
    return json.loads((ROOT / "docs" / "results" / folder / f"{scenario}.json").read_text())


@pytest.mark.parametrize("folder", sorted(TABLES))
def test_each_readme_table_is_the_one_its_json_files_print(folder: str) -> None:
    rows = [result_row(_summary(folder, name)) for name in PAPER_SCENARIOS]
    table = "\n".join([RESULT_TABLE_HEADER, *rows])
    assert table in README, f"README's docs/results/{folder} table differs from its JSON files:\n{table}"
    saved = (ROOT / "docs" / "results" / folder / "table.md").read_text()
    assert table in saved, f"docs/results/{folder}/table.md differs from its JSON files"


@pytest.mark.parametrize("folder", sorted(TABLES))
@pytest.mark.parametrize("scenario", PAPER_SCENARIOS)
def test_each_result_file_agrees_with_its_own_episodes(folder: str, scenario: str) -> None:
    summary = _summary(folder, scenario)
    outcomes = summary["outcomes"]
    n = len(outcomes)
    assert summary["scenario"] == scenario and summary["seed"] == 0
    assert summary["episodes"] == n == TABLES[folder]
    count = {name: outcomes.count(name) for name in ("success", "collision_obstacle", "collision_wall", "timeout")}
    assert sum(count.values()) == n, f"unknown outcomes in {set(outcomes)}"
    assert summary["success_rate"] == pytest.approx(count["success"] / n)
    assert summary["collision_obstacle_rate"] == pytest.approx(count["collision_obstacle"] / n)
    assert summary["collision_wall_rate"] == pytest.approx(count["collision_wall"] / n)
    assert summary["collision_rate"] == pytest.approx((count["collision_obstacle"] + count["collision_wall"]) / n)
    assert summary["timeout_rate"] == pytest.approx(count["timeout"] / n)
    assert summary["success_ci95"] == pytest.approx(list(wilson_interval(count["success"], n)))


def test_the_shipped_results_are_of_the_shipped_policy() -> None:
    for name in PAPER_SCENARIOS:
        policy = _summary("shipped", name)["policy"]
        assert Path(policy).parts[-3:] == ("policy", "shipped", "san_td3.pt"), f"{name}: evaluated {policy}"
