"""A privileged teacher: a dynamic-window planner that sees the true state (a training aid, never deployed).

It knows every obstacle's position and velocity, the walls and the target, and picks the (v, w) whose
short constant-command rollout makes the most progress while keeping clear of everything, assuming the
obstacles keep their current velocity. The depth student learns from it (behaviour cloning with DAgger, then
TD3 fine-tuning), which cuts training wall-clock by orders of magnitude; see `policy/distill.py`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robot.platform import (
    CAMERA_FORWARD_M,
    CONTROL_PERIOD_S,
    FOOTPRINT_RADIUS_M,
    V_MAX_MPS,
    W_MAX_RADPS,
    AccelerationLimits,
)
from sim.collision_geometry import obstacles_in_view
from sim.layout import TARGET_BASE_RADIUS_M


@dataclass(frozen=True)
class TeacherConfig:
    """Planner constants (ours)."""

    horizon_s: float = 1.6
    dt_s: float = 0.1
    v_samples: int = 6
    w_samples: int = 13
    safety_gap_m: float = 0.12
    """Rollouts that come nearer than this to anything are rejected (the episode's stop gap is 0.06 m)."""
    clearance_weight: float = 0.6
    clearance_cap_m: float = 0.6
    heading_weight: float = 0.3
    uncertainty_mps: float = 0.15
    """Growth of the berth given to moving obstacles per second of look-ahead."""
    fov_deg: float | None = None
    """When set, plan only around obstacles the camera has seen (inside this FOV) within `memory_s`.

    A teacher that dodges what the student cannot see gives labels the student cannot explain, and
    behaviour cloning averages them into mush; limiting the teacher to the camera's view keeps them imitable.
    """
    memory_s: float = 1.5
    belief_spread_mps: float | None = None
    """With `fov_deg`: when set, an obstacle out of view is planned around where the camera last saw it, its
    berth widened by this many m for every second since, instead of at its true place. The student's memory
    holds only where things were; a teacher that follows a walker after it left the view gives labels the
    student cannot explain, and one that forgets the spread steers as close past it as if it stood still."""
    belief_coast_s: float = 0.0
    """With `belief_spread_mps`: an obstacle out of view is planned where its last-seen velocity carries it from
    where it was last seen, for at most this many seconds (then it stands): what a tracker of the camera's
    frames could know. 0: standing where last seen. With `velocity_decay_s` it is not used: the last-seen
    velocity fades from the sighting on, so the obstacle is carried on by it and planned moving at what is
    left of it."""
    view_range_m: float = 8.0
    occlusion: bool = False
    """With `fov_deg`: an obstacle counts as seen only where part of it is in the camera's line of sight, not
    hidden behind nearer ones (discs in the horizontal plane, from the camera; the depth profile's band is at
    the camera's height, where a nearer cylinder or walker covers whatever stands behind it). Without it the
    teacher also knows what stood in the view behind others, which no depth frame shows."""
    turn_consistency_weight: float = 0.0
    """Penalty on turning differently from the robot's present yaw rate (per full range of w). Where two ways
    round score alike, the label then follows the way the robot already turns, which the student can read
    from its action history; without it, near-ties flip and regression averages them into straight ahead."""
    use_velocity: bool = True
    """False: plan as if obstacles stood still (the berth still grows with look-ahead), as a student that sees
    one depth frame must."""
    velocity_decay_s: float | None = None
    """With `use_velocity`: predict each obstacle carried on by a velocity that fades with this time constant
    (displacement v * tau * (1 - exp(-t / tau))) instead of kept for the whole look-ahead. A Brownian
    cylinder's velocity forgets itself within about half a second: planned as kept, it walls off 0.6 m of
    the way it will not go; planned as standing, the planner steers into the way it is going. None: kept."""
    search_until_found: bool = False
    """Until the robot's detector has found the target (`state["target_found"]`), search as the student must
    (`search_mode`), still keeping clear of everything, instead of heading for the target it knows. Most
    episodes start with the target out of view; a teacher that turns the short way to it gives labels the
    student cannot tell apart, and regression averages left and right into driving on ahead."""
    search_w_radps: float = 1.2
    search_mode: str = "spin"
    """How to search: "spin" turns on the spot; "waypoint" drives to the target memory's search waypoint
    (`state["search_waypoint_xy"]`, ahead of the start pose) and spins once there; "spin_then_waypoint"
    spins for `search_spin_s` first. A target hidden behind pedestrians is never found by turning alone."""
    search_spin_s: float | None = None
    """How long "spin_then_waypoint" spins first (None: one full turn at `search_w_radps`)."""
    search_reach_m: float = 0.5
    """Within this of the search waypoint the search turns on the spot (the waypoint is reached)."""
    look_weight: float = 0.0
    """With `fov_deg`: reward per candidate for how long ago the directions it would put in view were last in
    view (active perception). A camera of 69 degrees misses whatever walks in from the side; a planner that
    glances where it has not looked lately learns of it sooner. 0: off."""
    look_ahead_s: float = 0.5
    """When the glance is judged: the candidate's heading this far into its rollout."""
    look_cap_s: float = 2.0
    """Staleness counts up to this (older is as unknown as never seen)."""
    look_bins: int = 24
    """World-frame bearings (about the robot) whose staleness is kept."""
    acceleration_limited: bool = False
    """Roll each command out from the robot's present twist, reaching it at the base's acceleration limits
    (as `sim.world` tracks a command), instead of as an exact arc from the first instant. The arcs let a robot
    at full speed a stride from a walker read as able to stop."""


SEARCH_MODES = ("spin", "waypoint", "spin_then_waypoint")
ROLLOUT_SUBSTEPS = 5
"""Integration steps per `dt_s` of an acceleration-limited rollout (the sim tracks a command every 0.02 s)."""
ACCELERATION = AccelerationLimits()


class PrivilegedTeacher:
    """Dynamic-window planner over ground truth; `act(state)` -> (v, w)."""

    name = "teacher"

    def __init__(self, obstacle_radius_m: float, walls: np.ndarray, config: TeacherConfig | None = None) -> None:
        self.config = config or TeacherConfig()
        self.obstacle_radius = obstacle_radius_m
        self.walls = np.asarray(walls, dtype=float)
        cfg = self.config
        v = np.linspace(0.0, V_MAX_MPS, cfg.v_samples)
        w = np.linspace(-W_MAX_RADPS, W_MAX_RADPS, cfg.w_samples)
        self.candidates = np.stack(np.meshgrid(v, w, indexing="ij"), -1).reshape(-1, 2)
        self.times = np.arange(1, round(cfg.horizon_s / cfg.dt_s) + 1) * cfg.dt_s
        self._carried = self.times if cfg.velocity_decay_s is None else faded_seconds(self.times, cfg.velocity_decay_s)
        self.reset()

    def reset(self) -> None:
        """Forget which obstacles were seen (only matters with `fov_deg`)."""
        self._last_seen_s: np.ndarray | None = None
        self._seen_xy: np.ndarray | None = None
        self._seen_vel: np.ndarray | None = None
        self._planned: np.ndarray | None = None
        """The mask `visible_obstacles` last gave: what the last `act` planned with."""
        self._clock_s = 0.0
        self._stale_s = np.full(self.config.look_bins, self.config.look_cap_s)
        """Seconds since each world-frame bearing was last inside the FOV (capped)."""

    def visible_obstacles(self, state: dict[str, np.ndarray]) -> np.ndarray:
        """Boolean mask of obstacles the planner may use: all, or those seen within the memory window."""
        n = len(state["obstacle_xy"])
        if self.config.fov_deg is None:
            return np.ones(n, bool)
        if self._last_seen_s is None or len(self._last_seen_s) != n:
            self._last_seen_s = np.full(n, -np.inf)
            self._seen_xy = np.array(state["obstacle_xy"], dtype=float)
            self._seen_vel = np.zeros_like(self._seen_xy)
            self._clock_s = 0.0
        in_view = obstacles_in_view(state["robot_pose"], state["obstacle_xy"], self.obstacle_radius,
                                    self.config.fov_deg, self.config.view_range_m)
        if self.config.occlusion:
            in_view &= self._in_line_of_sight(state)
        self._last_seen_s[in_view] = self._clock_s
        self._seen_xy[in_view] = state["obstacle_xy"][in_view]
        if "obstacle_vel" in state:  # a visibility query may come with positions alone
            self._seen_vel[in_view] = state["obstacle_vel"][in_view]
        usable = self._clock_s - self._last_seen_s <= self.config.memory_s
        self._clock_s += CONTROL_PERIOD_S  # act() is called once per control tick
        self._planned = usable
        return usable

    def remembered_obstacles(self, count: int) -> np.ndarray:
        """Boolean mask of the `count` obstacles the last `act` planned with (all, without `fov_deg`), without
        advancing the memory's clock: what a student could know of from what it saw."""
        if self.config.fov_deg is None:
            return np.ones(count, bool)
        if self._planned is None or len(self._planned) != count:
            return np.zeros(count, bool)
        return self._planned.copy()

    def _in_line_of_sight(self, state: dict[str, np.ndarray], rays: int = 9) -> np.ndarray:
        """Boolean mask of obstacles of which some part inside the FOV is not covered by a nearer one, seen from
        the camera: each obstacle's angular extent sampled at `rays` bearings."""
        x, y, yaw = state["robot_pose"]
        camera = np.array([x + CAMERA_FORWARD_M * np.cos(yaw), y + CAMERA_FORWARD_M * np.sin(yaw)])
        rel = np.asarray(state["obstacle_xy"], float) - camera
        dist = np.linalg.norm(rel, axis=1)
        bearing = np.angle(np.exp(1j * (np.arctan2(rel[:, 1], rel[:, 0]) - yaw)))
        half = np.arcsin(np.clip(self.obstacle_radius / np.maximum(dist, self.obstacle_radius), 0.0, 1.0))
        samples = bearing[:, None] + half[:, None] * np.linspace(-1.0, 1.0, rays)[None, :]  # (n, rays)
        nearer = dist[None, :] < dist[:, None]  # [i, j]: j is nearer than i
        covered = (np.abs(np.angle(np.exp(1j * (samples[:, :, None] - bearing[None, None, :]))))
                   < half[None, None, :]) & nearer[:, None, :]
        open_ray = ~covered.any(-1) & (np.abs(samples) < np.radians(self.config.fov_deg) / 2)
        return open_ray.any(-1)

    def believed_obstacles(self, state: dict[str, np.ndarray], usable: np.ndarray
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Positions, velocities and extra berth (m) to plan the `usable` obstacles with: the truth and no
        extra, or, with `belief_spread_mps`, for those out of view where each was last seen, standing (or
        carried on by its last-seen velocity for up to `belief_coast_s`), with a berth grown by the time since
        (the velocity of an obstacle out of view is unknown). Call it right after `visible_obstacles` for the
        same tick, as `_score` does."""
        xy, vel = state["obstacle_xy"][usable], state["obstacle_vel"][usable]
        spread = self.config.belief_spread_mps
        if self.config.fov_deg is None or spread is None:
            return xy, vel, np.zeros(len(xy))
        # visible_obstacles has advanced the clock one tick past the sighting it just recorded.
        age_s = np.round(self._clock_s - CONTROL_PERIOD_S - self._last_seen_s[usable], 6)
        out_of_view = age_s > 0.0
        tau = self.config.velocity_decay_s
        seen_vel = self._seen_vel[usable]
        if tau is None:  # carried on at its last-seen velocity for up to belief_coast_s, then standing
            carried, moving = np.minimum(age_s, self.config.belief_coast_s), np.zeros_like(seen_vel)
        else:  # carried on by its velocity fading since the sighting, and planned moving at what is left
            carried, moving = faded_seconds(age_s, tau), seen_vel * np.exp(-age_s / tau)[:, None]
        coasted = self._seen_xy[usable] + seen_vel * carried[:, None]
        return (np.where(out_of_view[:, None], coasted, xy),
                np.where(out_of_view[:, None], moving, vel), spread * age_s)

    def _rollout(self, pose: np.ndarray, twist: np.ndarray | None = None) -> np.ndarray:
        """(K, T, 2) robot positions for every candidate under constant (v, w) (exact unicycle arcs), or with
        `acceleration_limited`, reached from `twist` ((v, lateral, w), the body frame)."""
        if self.config.acceleration_limited:
            return self._limited_rollout(pose, np.zeros(3) if twist is None else twist)
        x, y, yaw = pose
        v = self.candidates[:, 0:1]
        w = self.candidates[:, 1:2]
        t = self.times[None, :]
        straight = np.abs(w) < 1e-6
        w_safe = np.where(straight, 1.0, w)
        heading = yaw + w * t
        dx = np.where(straight, v * t * np.cos(yaw), v / w_safe * (np.sin(heading) - np.sin(yaw)))
        dy = np.where(straight, v * t * np.sin(yaw), -v / w_safe * (np.cos(heading) - np.cos(yaw)))
        return np.stack([x + dx, y + dy], -1)

    def _limited_rollout(self, pose: np.ndarray, twist: np.ndarray) -> np.ndarray:
        """The rollout integrated every `dt_s / ROLLOUT_SUBSTEPS` with the command's change clipped per step."""
        k, h = len(self.candidates), self.config.dt_s / ROLLOUT_SUBSTEPS
        goal_v, goal_w = self.candidates[:, 0], self.candidates[:, 1]
        v, w = np.full(k, float(twist[0])), np.full(k, float(twist[-1]))
        x, y, yaw = (np.full(k, float(value)) for value in pose)
        dv, dw = ACCELERATION.linear_mps2 * h, ACCELERATION.angular_radps2 * h
        path = np.empty((k, len(self.times), 2))
        for step in range(1, len(self.times) * ROLLOUT_SUBSTEPS + 1):
            v += np.clip(goal_v - v, -dv, dv)
            w += np.clip(goal_w - w, -dw, dw)
            x += v * np.cos(yaw) * h
            y += v * np.sin(yaw) * h
            yaw += w * h
            if step % ROLLOUT_SUBSTEPS == 0:
                path[:, step // ROLLOUT_SUBSTEPS - 1, 0], path[:, step // ROLLOUT_SUBSTEPS - 1, 1] = x, y
        return path

    def act(self, state: dict[str, np.ndarray]) -> np.ndarray:
        return self.act_with_regret(state)[0]

    def act_with_regret(self, state: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """(v, w) and every candidate's regret against it, shaped (v_samples, w_samples) over the grid.

        Call once per control tick, as `act` (the FOV memory's clock advances). The regret grid tells a
        student how much worse each other command is, not only which one is best: where the student cannot
        tell two good ways round apart, a loss on it prefers a command that is good under both (slower, or
        one side) to their average, which regression onto the labels alone drives into the obstacle.
        """
        score, min_gap = self._score(state)
        regret = candidate_regret(score, min_gap, self.config.safety_gap_m)
        pick = int(np.argmin(regret))  # the first of the best, as argmax of the score
        return self.candidates[pick].astype(np.float32), regret.reshape(self.config.v_samples, self.config.w_samples)

    def candidate_gaps(self, state: dict[str, np.ndarray]) -> np.ndarray:
        """Every candidate's smallest rollout gap to anything (m), as the pick sees it (`policy.danger` reads it).
        With `fov_deg` this advances the memory's clock, as `act` does."""
        return self._score(state)[1]

    def _score(self, state: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Every candidate's planner score (higher is better) and its rollout's smallest gap to anything."""
        cfg = self.config
        pose = state["robot_pose"]
        target = state["target_xy"]
        look = self._look_value(float(pose[2])) if cfg.look_weight and cfg.fov_deg is not None else None
        searching = cfg.search_until_found and not bool(state.get("target_found", True))
        spinning = searching and self._search_spins(state)
        if searching and not spinning:
            target = np.asarray(state["search_waypoint_xy"], float)
        path = self._rollout(pose, state.get("robot_twist"))  # (K, T, 2)
        gap = np.full(path.shape[:2], np.inf)
        usable = self.visible_obstacles(state)
        if usable.any():
            xy, vel, berth = self.believed_obstacles(state, usable)
            vel = vel * float(cfg.use_velocity)
            future = xy[None, :, :] + self._carried_s()[:, None, None] * vel[None, :, :]
            d = np.linalg.norm(path[:, :, None, :] - future[None], axis=-1) - berth  # (K, T, N)
            # Their velocities wander (Brownian): the further ahead, the wider the berth.
            gap = d.min(axis=2) - self.obstacle_radius - FOOTPRINT_RADIUS_M - cfg.uncertainty_mps * self.times[None, :]
        w = self.walls
        px, py = path[..., 0:1], path[..., 1:2]
        dx = np.maximum(np.maximum(w[:, 0] - px, px - w[:, 2]), 0.0)
        dy = np.maximum(np.maximum(w[:, 1] - py, py - w[:, 3]), 0.0)
        wall_gap = np.hypot(dx, dy).min(axis=-1) - FOOTPRINT_RADIUS_M
        gap = np.minimum(gap, wall_gap)
        min_gap = gap.min(axis=1)
        if spinning:
            # Turn left at the search rate, as slowly forward as keeps clear.
            clearance = cfg.clearance_weight * np.minimum(min_gap, cfg.clearance_cap_m)
            speed, turn = self.candidates[:, 0], self.candidates[:, 1]
            return clearance - np.abs(turn - cfg.search_w_radps) / (2 * W_MAX_RADPS) - 0.2 * speed / V_MAX_MPS, min_gap
        final = path[:, -1, :]
        start_dist = np.linalg.norm(target - pose[:2]) - TARGET_BASE_RADIUS_M - FOOTPRINT_RADIUS_M
        dist_to_target = np.linalg.norm(final - target, axis=1) - TARGET_BASE_RADIUS_M - FOOTPRINT_RADIUS_M
        # A rollout that reaches the target first is judged only up to that point.
        reach = np.linalg.norm(path - target, axis=-1) - TARGET_BASE_RADIUS_M - FOOTPRINT_RADIUS_M <= 0.12
        reached = reach.any(axis=1)
        first = np.where(reached, reach.argmax(axis=1), len(self.times) - 1)
        until_reached = np.arange(len(self.times))[None, :] <= first[:, None]
        min_gap = np.where(until_reached, gap, np.inf).min(axis=1)
        clearance = cfg.clearance_weight * np.minimum(min_gap, cfg.clearance_cap_m)
        progress = start_dist - np.where(reached, 0.0, dist_to_target)
        final_heading = pose[2] + self.candidates[:, 1] * self.times[-1]
        bearing = np.arctan2(target[1] - final[:, 1], target[0] - final[:, 0])
        heading_error = np.abs(np.angle(np.exp(1j * (bearing - final_heading))))
        score = progress + clearance - cfg.heading_weight * heading_error / np.pi
        if look is not None:
            score = score + cfg.look_weight * look
        if cfg.turn_consistency_weight:
            w_now = float(state["robot_twist"][-1])  # (v, lateral, w)
            score = score - cfg.turn_consistency_weight * np.abs(self.candidates[:, 1] - w_now) / (2 * W_MAX_RADPS)
        return score, min_gap

    def _carried_s(self) -> np.ndarray:
        """Per look-ahead time, how many seconds of its present velocity an obstacle is predicted to cover."""
        return self._carried

    def _bin_centres(self) -> np.ndarray:
        return (np.arange(self.config.look_bins) + 0.5) * (2 * np.pi / self.config.look_bins) - np.pi

    def _in_fov(self, heading: np.ndarray) -> np.ndarray:
        """(len(heading), look_bins): which bearing bins lie inside the FOV at each heading."""
        off = np.angle(np.exp(1j * (self._bin_centres()[None, :] - np.asarray(heading, float)[:, None])))
        return np.abs(off) < np.radians(self.config.fov_deg) / 2

    def _look_value(self, yaw: float) -> np.ndarray:
        """Per candidate, the mean staleness (0..1) of the bearings its heading `look_ahead_s` on puts in view;
        then ages every bin and refreshes the ones in view now (once per tick, from `_score`)."""
        cfg = self.config
        ahead = yaw + self.candidates[:, 1] * cfg.look_ahead_s
        view = self._in_fov(ahead)
        value = (view * self._stale_s[None, :]).sum(1) / np.maximum(view.sum(1), 1) / cfg.look_cap_s
        self._stale_s = np.minimum(self._stale_s + CONTROL_PERIOD_S, cfg.look_cap_s)
        self._stale_s[self._in_fov(np.array([yaw]))[0]] = 0.0
        return value

    def _search_spins(self, state: dict[str, np.ndarray]) -> bool:
        """Whether a searching tick turns on the spot (else it drives to the search waypoint)."""
        cfg = self.config
        if cfg.search_mode not in SEARCH_MODES:
            raise ValueError(f"search_mode {cfg.search_mode!r}: expected one of {', '.join(SEARCH_MODES)}")
        if cfg.search_mode == "spin":
            return True
        spin_s = 2 * np.pi / cfg.search_w_radps if cfg.search_spin_s is None else cfg.search_spin_s
        if cfg.search_mode == "spin_then_waypoint" and float(state["search_s"]) < spin_s:
            return True
        return bool(np.linalg.norm(state["search_waypoint_xy"] - state["robot_pose"][:2]) < cfg.search_reach_m)


def faded_seconds(t_s: np.ndarray, tau_s: float) -> np.ndarray:
    """Seconds' worth of its velocity an obstacle covers in `t_s` when that velocity fades with time constant
    `tau_s`: tau (1 - exp(-t / tau)), t for t << tau, tau at most (`TeacherConfig.velocity_decay_s`)."""
    return tau_s * (1.0 - np.exp(-np.asarray(t_s, float) / tau_s))


REJECT_REGRET = 0.5
"""Regret of a command that breaks the safety gap, on top of the worst command that keeps it."""
REJECT_REGRET_PER_M = 2.0
"""And per metre it comes closer than the gap (capped at 1 m), so nearer misses cost more."""


def candidate_regret(score: np.ndarray, min_gap: np.ndarray, safety_gap_m: float) -> np.ndarray:
    """Regret of each candidate against the teacher's pick: 0 for the pick, score differences among the commands
    that keep the safety gap, and more than any of those for every command that breaks it."""
    valid = min_gap >= safety_gap_m
    if not valid.any():  # the pick is the command that comes least close
        return REJECT_REGRET_PER_M * np.minimum(min_gap.max() - min_gap, 1.0)
    best, worst = score[valid].max(), score[valid].min()
    deficit = np.clip(safety_gap_m - min_gap, 0.0, 1.0)
    return np.where(valid, best - score, best - worst + REJECT_REGRET + REJECT_REGRET_PER_M * deficit)
