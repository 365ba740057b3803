"""The success estimator against MuJoCo ground truth: every approach ends SUCCEEDED, never early."""

from safety.estimator_eval import evaluate_success_estimator


def test_estimator_declares_success_near_but_not_before_15_cm():
    result = evaluate_success_estimator(episodes=6, seed=100)
    assert result["outcomes"] == {"succeeded": 6}
    assert result["true_gap_at_succeeded_max_m"] <= 0.15 + 0.02
    assert result["true_gap_at_succeeded_min_m"] > 0.03
    assert abs(result["estimate_error_mean_m"]) < 0.05
