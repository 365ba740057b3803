"""`sanav bench sim`: environment steps per second on one core, the RGB frame rate, and the sim camera's frame cost.

Each run steps the real env (physics, obstacle motion, depth, D435 noise, detection emulation, reward) with
a fixed pseudo-random action sequence, resetting at episode ends, pinned to one core. Medians over runs,
because this machine is shared and noisy.

The sim camera's frame (colour, depth model, z16, as the world node publishes it) is timed back-to-back and
paced at the camera's 10 Hz with the process asleep in between, because the second is what the stack pays:
on this machine a frame after a 100 ms sleep cost 1.8-2.7 times a back-to-back one (caches gone cold), which
is why the sim profile renders 424x240.
"""

from __future__ import annotations

import contextlib
import os
import statistics
import time
from collections.abc import Iterator

import numpy as np


@contextlib.contextmanager
def _pinned_to_one_core() -> Iterator[None]:
    """The calling thread on its last allowed core for the measurement, and back on all of them after.

    Not left pinned: a caller that goes on (a test session, a notebook) would run every later thread and child
    process it starts on that one core, where a real-time waiter then starves the processes it waits for.
    """
    if not hasattr(os, "sched_setaffinity"):
        yield
        return
    allowed = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {max(allowed)})
    try:
        yield
    finally:
        os.sched_setaffinity(0, allowed)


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
    with _pinned_to_one_core():
        return _bench_sim_pinned(scenario, steps, runs, rgb_frames)


def _bench_sim_pinned(scenario: str, steps: int, runs: int, rgb_frames: int) -> dict:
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
    for width, height in ((640, 480), (424, 240)):
        result[f"sim_camera_frame_ms ({width}x{height})"] = _camera_frame_ms(env.world, width, height, rgb_frames)
    env.close()
    return result


def _camera_frame_ms(world, width: int, height: int, frames: int, period_s: float = 0.1) -> dict:
    """Median ms of one `camera_images` frame, back-to-back and paced (asleep for the rest of each period)."""
    from sim.d435 import D435Config
    from sim.world_node import camera_images

    camera, rng = D435Config(width=width, height=height), np.random.default_rng(0)
    camera_images(world, camera, rng, 0)

    def timed(paced: bool) -> float:
        costs = []
        for _ in range(frames):
            if paced:
                time.sleep(period_s)
            start = time.perf_counter()
            camera_images(world, camera, rng, 0)
            costs.append((time.perf_counter() - start) * 1e3)
        return statistics.median(costs)

    return {"back_to_back": timed(False), "paced_10hz": timed(True)}
