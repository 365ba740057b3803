"""The deployed perception pipeline inside the in-process evaluation loop: `sanav eval --pipeline`.

Training and the plain harness read the target from the emulated detection (geometry, `sim.detection_emulation`),
which the stack never sees: there, the policy service runs the cone detector on the camera's colour frame and
builds the SAN's histories from its readings. This controller does exactly what the service does, with the same
`PolicyCore` (detector, target depth from the full-resolution depth, observation builder, policy), on the
frames the sim world node would publish (analytic colour and D435-model depth at the sim profile's size).
Only transport and real-time pacing are left out, so `sanav eval --pipeline --supervisor` is the in-process
twin of `sanav sim`.
"""

from __future__ import annotations

import numpy as np

from sim.d435 import D435Config
from sim.world_node import camera_images


def sim_profile_camera() -> D435Config:
    """The sim profile's camera ([nodes.sim_world] width, height), so the twin renders what the stack does."""
    import msgspec

    from robot.runtime import load_profile
    from sim.world_node import SimWorldOptions

    options = msgspec.convert(load_profile("sim").node_options("sim_world"), SimWorldOptions)
    return D435Config(width=options.width, height=options.height)


SIM_CAMERA = sim_profile_camera()


class PipelineController:
    """Renders the camera frames from the env's world and runs the policy service's core on them."""

    def __init__(self, policy: str, camera: D435Config = SIM_CAMERA, seed: int = 0) -> None:
        from policy.detection.cone import ConeDetector
        from policy.service import PolicyCore, load_runner

        self.core = PolicyCore(load_runner(policy), ConeDetector())
        self.name = f"{self.core.runner.name}+pipeline"
        self.camera = camera
        self.env = None
        self._seed = seed
        self._episodes = 0
        self._rng = np.random.default_rng(seed)
        self._stamp_ns = 0

    def bind(self, env) -> None:
        self.env = env

    def reset(self) -> None:
        self.core.reset()
        # The depth model's noise draws from its own stream, so the env's episode stays the same.
        self._rng = np.random.default_rng((self._seed, self._episodes))
        self._episodes += 1

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        if self.env is None:
            raise RuntimeError("PipelineController needs bind(env) before act()")
        self._stamp_ns += 100_000_000
        colour, depth = camera_images(self.env.world, self.camera, self._rng, self._stamp_ns)
        return np.asarray(self.core.tick(colour, depth).action, np.float32)
