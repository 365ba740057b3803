"""`sanav eval --pipeline`: the policy service's core (cone detector, histories) on frames rendered in-process."""

from __future__ import annotations

import numpy as np

from policy.evaluation import evaluate
from policy.pipeline_eval import PipelineController
from sim.env import CrowdNavEnv
from sim.observation import TARGET_U, TARGET_VISIBLE
from sim.world_node import camera_images


def test_detector_reading_matches_the_emulation_on_clear_views() -> None:
    """Where the emulated detection sees the cone, the service's detector on the rendered frame sees it too,
    at the same place in the observation's coordinates."""
    env = CrowdNavEnv(scenario="static4")
    controller = PipelineController("scripted")
    compared = 0
    for seed in range(40):
        obs, _info = env.reset(seed=seed)
        controller.reset()
        out = controller.core.tick(*camera_images(env.world, controller.camera, np.random.default_rng(0), 1))
        if obs["target"][TARGET_VISIBLE] > 0.5:
            assert out.reading.visible
            assert abs(out.reading.u - obs["target"][TARGET_U]) < 0.03
            compared += 1
    assert compared >= 4


def test_pipeline_episodes_run_with_fixed_seeds() -> None:
    results = evaluate("static4", "scripted", 2, seed=3, workers=1, pipeline=True, supervised=True)
    assert [r.seed for r in results] == [3, 4]
    assert all(r.outcome in ("success", "collision_obstacle", "collision_wall", "timeout") for r in results)
    assert all(r.stats["time_s"] > 0 for r in results)


def test_pipeline_renders_at_the_size_asked_and_refuses_nonsense(tmp_path) -> None:
    """`--camera WxH` sizes the rendered frames (the JSON says which); a bad size is a clear error."""
    import json

    from typer.testing import CliRunner

    from robot.cli import app

    runner = CliRunner()
    out = tmp_path / "eval.json"
    result = runner.invoke(app, ["eval", "--scenario", "static4", "--episodes", "1", "--workers", "1",
                                 "--policy", "scripted", "--pipeline", "--camera", "212x120", "--json", str(out)])
    assert result.exit_code == 0, result.output
    assert json.loads(out.read_text())["pipeline_camera"] == [212, 120]
    for bad in (["--pipeline", "--camera", "wide"], ["--pipeline", "--camera", "8x8"], ["--camera", "424x240"]):
        result = runner.invoke(app, ["eval", "--scenario", "static4", "--episodes", "1", "--policy", "scripted", *bad])
        assert result.exit_code != 0 and "--camera" in result.output, result.output
