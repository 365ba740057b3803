"""`sanav compare`: two evaluations paired episode by episode, with the exact McNemar test."""

import json
import math
import subprocess
import sys

import pytest

from policy.compare import CompareError, compare_paths, mcnemar_exact, paired
from policy.evaluation import evaluate, summarise, write_json


def summary(outcomes: list[str], scenario: str = "dynamic8", seed: int = 0) -> dict:
    return {"scenario": scenario, "seed": seed, "episodes": len(outcomes), "outcomes": outcomes}


def test_mcnemar_matches_the_binomial_tail_by_hand() -> None:
    # 0 against 5: both one-sided tails are 1/32, two-sided 2/32.
    assert mcnemar_exact(0, 5) == pytest.approx(2 / 32)
    assert mcnemar_exact(5, 0) == pytest.approx(2 / 32)
    # 2 against 8: P(X <= 2) for Binomial(10, 1/2) = (1 + 10 + 45) / 1024.
    assert mcnemar_exact(2, 8) == pytest.approx(2 * 56 / 1024)
    # An even split, or nothing discordant, says nothing: p = 1.
    assert mcnemar_exact(4, 4) == 1.0
    assert mcnemar_exact(0, 0) == 1.0


def test_only_the_discordant_episodes_count() -> None:
    a = summary(["success", "success", "collision_obstacle", "timeout", "success", "collision_obstacle"])
    b = summary(["success", "collision_obstacle", "success", "success", "success", "collision_wall"])
    result = paired(a, b)
    assert (result.a_only, result.b_only) == (1, 2)
    assert result.a_success == pytest.approx(3 / 6)
    assert result.b_success == pytest.approx(4 / 6)
    assert result.p_value == pytest.approx(mcnemar_exact(1, 2))
    assert result.p_value == 1.0  # 1 against 2: twice P(X <= 1) for Binomial(3, 1/2) = 2 * 4 / 8, capped at 1
    assert result.episodes == 6 and result.scenario == "dynamic8"


@pytest.mark.parametrize(("b", "reason"), [
    (summary(["success"] * 4, seed=1), "seed"),
    (summary(["success"] * 4, scenario="dynamic12"), "scenario"),
    (summary(["success"] * 5), "episodes"),
    ({"scenario": "dynamic8", "seed": 0, "episodes": 4}, "outcomes"),
])
def test_evaluations_of_other_episodes_are_refused_by_name(b: dict, reason: str) -> None:
    with pytest.raises(CompareError, match=reason):
        paired(summary(["success"] * 4), b)


def test_real_evaluations_pair_and_folders_match_by_scenario(tmp_path) -> None:
    """The scripted controller against itself on real static4 episodes: identical, so nothing discordant;
    folders pair only the scenarios both hold."""
    results = evaluate("static4", "scripted", 3, seed=0, workers=1)
    real = summarise(results, "static4", "scripted", 0)
    for folder in ("a", "b"):
        write_json(real, tmp_path / folder / "static4.json")
    write_json(summary(["success"]), tmp_path / "a" / "dynamic8.json")  # only in A: skipped
    rows = compare_paths(tmp_path / "a", tmp_path / "b")
    assert [r.scenario for r in rows] == ["static4"]
    assert (rows[0].a_only, rows[0].b_only, rows[0].p_value) == (0, 0, 1.0)
    assert rows[0].a_success == rows[0].b_success == real["success_rate"]
    with pytest.raises(CompareError, match="two JSON files or two folders"):
        compare_paths(tmp_path / "a", tmp_path / "b" / "static4.json")
    (tmp_path / "broken.json").write_text("{not json")
    with pytest.raises(CompareError, match="not an evaluation JSON"):
        compare_paths(tmp_path / "broken.json", tmp_path / "b" / "static4.json")


def test_cli_prints_the_table_and_fails_cleanly(tmp_path) -> None:
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps(summary(["success"] * 6 + ["timeout"] * 4)))
    b.write_text(json.dumps(summary(["timeout"] * 6 + ["success"] * 4)))
    out = tmp_path / "cmp.json"
    proc = subprocess.run([sys.executable, "-m", "robot.cli", "compare", str(a), str(b), "--json", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "| dynamic8 | 0.600 | 0.400 | 6 | 4 |" in proc.stdout
    row = json.loads(out.read_text())["rows"][0]
    assert row["p_value"] == pytest.approx(mcnemar_exact(6, 4))
    assert math.isclose(row["p_value"], 2 * (1 + 10 + 45 + 120 + 210) / 1024)
    proc = subprocess.run([sys.executable, "-m", "robot.cli", "compare", str(a), str(tmp_path / "absent.json")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "no such file" in proc.stderr and "Traceback" not in proc.stderr
