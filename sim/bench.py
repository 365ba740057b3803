"""`sanav bench sim`: environment steps per second on one core, and the RGB frame rate.

Each run steps the real env (physics, obstacle motion, depth, D435 noise, detection emulation, reward) with
a fixed pseudo-random action sequence, resetting at episode ends, pinned to one core. Medians over runs,
because this machine is shared and noisy.
"""

from __future__ import annotations

import os
import statistics
import time

import numpy as np


def _pin_one_core() -> None:
    if hasattr(os, "sched_setaffinity"):
        cores = sorted(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cores[-1]})


def _steps_per_second(env, steps: int, rng: np.random.Generator) -> float:
    actions = np.stack([rng.uniform(0.0, 0.55, steps), rng.uniform(-1.5, 1.5, steps)], -1).astype(np.float32)
    env.reset(seed=int(rng.integers(1 << 30)))
    start = time.perf_counter()
    for action in actions:
        _obs, _r, terminated, truncated, _info = env.step(action)
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - start)


def _summary(values: list[float]) -> dict:
    return {"median": statistics.median(values), "runs": values}


def bench_sim(scenario: str = "dynamic12", steps: int = 3000, runs: int = 5, rgb_frames: int = 20) -> dict:
    """Median env steps/s per depth backend, and RGB frames/s at 640x480 per colour backend."""
    _pin_one_core()
    from sim.env import CrowdNavEnv

    result: dict = {"scenario": scenario, "steps_per_run": steps}
    rng = np.random.default_rng(0)
    for backend in ("prism", "mujoco"):
        try:
            env = CrowdNavEnv(scenario=scenario, depth_backend=backend)
            env.reset(seed=0)
        except NotImplementedError:
            continue
        _steps_per_second(env, 200, rng)  # warm-up
        result[f"env_steps_per_s ({backend} depth)"] = _summary([_steps_per_second(env, steps, rng) for _ in range(runs)])
        env.close()
    env = CrowdNavEnv(scenario=scenario)
    env.reset(seed=0)
    for backend in ("mujoco", "prism"):
        env.world.render_rgb(640, 480, backend=backend)
        rates = []
        for _ in range(max(1, runs // 2)):
            start = time.perf_counter()
            for _ in range(rgb_frames):
                env.world.render_rgb(640, 480, backend=backend)
            rates.append(rgb_frames / (time.perf_counter() - start))
        result[f"rgb_frames_per_s (640x480, {backend})"] = _summary(rates)
    env.close()
    return result
