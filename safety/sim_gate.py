"""The safety supervisor inside the in-process evaluation loop: `sanav eval --supervisor`.

On the robot and in `sanav sim`, the base only ever gets the supervisor's output: the policy's command
clamped, slowed down near obstacles and rate-limited, and the episode ends when the supervisor says so. An
evaluation of the bare policy therefore measures something that is never deployed. This wrapper runs the very
same `SafetySupervisor` core, with the thresholds the sim profile gives the safety node, between the
controller and the env, one tick per control step, fed the way the node is fed: the ultrasonic range, the
camera's liveness, the target detection and the odometry pose. A terminal supervisor state ends the episode
with its outcome, as the stack does.
"""

from __future__ import annotations

import numpy as np

from robot.platform import CONTROL_PERIOD_S
from safety.rules import Outcome
from safety.supervisor import SafetyState, SafetySupervisor, SupervisorConfig
from sim.observation import TARGET_DEPTH, TARGET_DEPTH_VALID, TARGET_U, TARGET_VISIBLE


def sim_profile_supervisor_config() -> SupervisorConfig:
    """The thresholds `sanav sim`'s safety node runs with (sim profile, its [nodes.safety] options)."""
    from robot.runtime import load_profile
    from safety.node import parse_options, supervisor_config

    profile = load_profile("sim")
    return supervisor_config(profile, parse_options(profile.node_options("safety")), profile.rates.safety_hz)


class SupervisedController:
    """A controller whose commands pass through the safety supervisor before they reach the env."""

    def __init__(self, inner, config: SupervisorConfig | None = None, seed: int = 0,
                 proposal_latency_s: float = 0.0) -> None:
        if not 0.0 <= proposal_latency_s < CONTROL_PERIOD_S:
            raise ValueError(f"proposal_latency_s {proposal_latency_s}: expected [0, {CONTROL_PERIOD_S})")
        self.proposal_latency_s = proposal_latency_s
        self.inner = inner
        self.name = f"{inner.name}+supervisor"
        self.config = config or sim_profile_supervisor_config()
        self.env = None
        self._seed = seed
        self._episodes = 0
        self.supervisor = SafetySupervisor(self.config)
        self._now = 0.0
        self.gated_ticks = 0
        """Ticks whose safe command differed from the proposal (slowed, limited or held)."""

    def bind(self, env) -> None:
        self.env = env
        if hasattr(self.inner, "bind"):
            self.inner.bind(env)

    def reset(self) -> None:
        self.inner.reset()
        self.supervisor = SafetySupervisor(self.config)
        # The ranger's noise draws from its own stream, so gating never shifts the env's episode.
        self._sensor_rng = np.random.default_rng((self._seed, self._episodes))
        self._episodes += 1
        self._now = 0.0
        self.gated_ticks = 0
        self.supervisor.request_start(self._now)

    @property
    def terminal_outcome(self) -> str | None:
        """The supervisor's verdict once it has latched one (a fault counts as a collision: the robot failed)."""
        state = self.supervisor.state
        if not state.is_terminal:
            return None
        outcome = state.outcome
        return (outcome or Outcome.COLLISION_OBSTACLE).value if state is not SafetyState.ESTOP else None

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        if self.env is None:
            raise RuntimeError("SupervisedController needs bind(env) before act()")
        now = self._now
        sup = self.supervisor
        world = self.env.world
        sup.on_range(now, world.ultrasonic_range(self._sensor_rng))
        sup.on_camera_frame(now)
        target = obs["target"]
        depth = float(target[TARGET_DEPTH]) if target[TARGET_DEPTH_VALID] > 0.5 else 0.0
        sup.on_target(now, bool(target[TARGET_VISIBLE] > 0.5), float(target[TARGET_U]), depth)
        x, y, yaw = self.env.odometry_pose
        sup.on_odometry_pose(now, float(x), float(y), float(yaw))
        proposal = np.asarray(self.inner.act(obs), dtype=np.float32)
        # As in the stack: the gate ticks at its own rate through the period; the proposal reaches it
        # `proposal_latency_s` after the frame, and the base takes the gate's output at the next world step.
        arrives = now + self.proposal_latency_s
        ticks = max(1, round(CONTROL_PERIOD_S / self.config.tick_period_s))
        fed = False
        for j in range(ticks + 1):
            at = now + j * CONTROL_PERIOD_S / ticks
            if not fed and at + 1e-12 >= arrives:
                sup.on_policy_command(arrives, float(proposal[0]), float(proposal[1]))
                fed = True
            if j or not self.proposal_latency_s:
                result = sup.tick(at)
            if sup.state.is_terminal:
                break
        self._now = now + CONTROL_PERIOD_S
        safe = np.array([result.command.v_mps, result.command.w_radps], np.float32)
        if not np.allclose(safe, proposal, atol=1e-4):
            self.gated_ticks += 1
        return safe
