"""The evaluation harness: Wilson intervals, fixed seeds per episode index, the metrics it reports."""

import json
import subprocess
import sys

import pytest

from policy.evaluation import evaluate, summarise, wilson_interval


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(97, 100)
    assert lo == pytest.approx(0.9155, abs=1e-3) and hi == pytest.approx(0.9897, abs=1e-3)
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(10, 10)[1] == 1.0
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_episode_index_fixes_the_seed_whatever_the_worker_count():
    one = evaluate("static4", "scripted", 4, seed=11, workers=1)
    two = evaluate("static4", "scripted", 4, seed=11, workers=2)
    assert [r.seed for r in one] == [11, 12, 13, 14]
    assert [(r.outcome, r.stats["time_s"]) for r in one] == [(r.outcome, r.stats["time_s"]) for r in two]


def test_summary_rates_sum_to_one():
    results = evaluate("static4", "scripted", 6, seed=0, workers=1)
    summary = summarise(results, "static4", "scripted", 0)
    total = summary["success_rate"] + summary["collision_rate"] + summary["timeout_rate"]
    assert total == pytest.approx(1.0)
    for key in ("success_ci95", "collision_ci95", "timeout_ci95", "mean_time_s", "episodes", "spl"):
        assert key in summary


def test_eval_cli_writes_json_and_plot(tmp_path):
    out, plot = tmp_path / "r.json", tmp_path / "t.png"
    proc = subprocess.run(
        [sys.executable, "-m", "robot.cli", "eval", "--scenario", "static4", "--episodes", "3", "--workers", "1",
         "--policy", "scripted",
         "--json", str(out), "--plot", str(plot), "--plot-episodes", "2"],
        capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out.read_text())
    assert data["episodes"] == 3 and data["scenario"] == "static4" and data["policy"] == "scripted"
    assert plot.stat().st_size > 10_000
    assert "success rate" in proc.stdout
