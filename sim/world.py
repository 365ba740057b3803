"""The MuJoCo world: arena, walls, obstacles, the target cone and a TurtleBot3 Burger-sized robot.

The robot is a planar body (slide x, slide y, hinge yaw) driven by velocity actuators that track the
differential-drive command (v along the heading, w about z) under acceleration limits; contacts with walls,
obstacles and the cone are physical (the actuators' force is limited, so the robot cannot push through).
Obstacles are mocap bodies moved by `sim.motion`; the world holds the largest obstacle count it is built
for and parks unused ones far outside the arena (the curriculum changes the count per episode).

Ground truth is computed analytically (footprint circle to cylinder/wall/cone surfaces), never from the
camera, so the episode rules judge the true state.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import math
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from robot.platform import (
    CAMERA_FORWARD_M,
    CAMERA_HEIGHT_M,
    CONTROL_PERIOD_S,
    FOOTPRINT_RADIUS_M,
    ULTRASONIC_FORWARD_M,
    ULTRASONIC_HEIGHT_M,
    V_MAX_MPS,
    V_MIN_MPS,
    W_MAX_RADPS,
    WHEEL_RADIUS_M,
    WHEEL_SEPARATION_M,
    AccelerationLimits,
)
from sim.d435 import D435Config
from sim.layout import TARGET_BASE_RADIUS_M, TARGET_HEIGHT_M, Layout
from sim.prism_depth import CameraRays, DepthFrame, PrismScene, TargetCone, render_depth
from sim.scenarios import Scenario

LABEL_NONE, LABEL_FLOOR, LABEL_WALL, LABEL_OBSTACLE, LABEL_TARGET = 0, 1, 2, 3, 4
WALL_THICKNESS_M = 0.1
PHYSICS_TIMESTEP_S = 0.02
PARK_XY = 1000.0
ULTRASONIC_MIN_M = 0.02
ULTRASONIC_MAX_M = 4.0
ULTRASONIC_HALF_ANGLE_DEG = 15.0

PEDESTRIAN_COLOURS = [(0.2, 0.3, 0.7), (0.6, 0.1, 0.1), (0.15, 0.5, 0.2), (0.5, 0.45, 0.4), (0.25, 0.25, 0.3)]
OBJECT_COLOUR = (0.25, 0.25, 0.28)
"""Static obstacles (not pedestrians)."""


@dataclass(frozen=True)
class WorldConfig:
    """Simulation settings that are not part of a scenario."""

    accel: AccelerationLimits = AccelerationLimits()
    odometry_noise: float = 0.02
    """Relative standard deviation of each wheel's speed reading."""
    ultrasonic_noise_m: float = 0.003
    actuation_latency_s: float = 0.0
    """Delay between a command and the base acting on it, in physics steps (0.02 s): robustness runs use 0.1 s,
    and 0.04-0.06 s models the simulated stack's frame-to-base latency."""


@dataclass
class Gaps:
    """Ground-truth gaps from the robot footprint to the nearest surface of each kind, in metres."""

    target: float
    obstacle: float
    wall: float

    def as_dict(self) -> dict[str, float]:
        return {"target_gap_m": self.target, "obstacle_gap_m": self.obstacle, "wall_gap_m": self.wall}


def _cone_vertices(radius: float, height: float, segments: int = 48) -> str:
    angles = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    ring = [f"{radius * math.cos(a):.5f} {radius * math.sin(a):.5f} 0" for a in angles]
    return " ".join([f"0 0 {height}", "0 0 0", *ring])


def arena_walls(scenario: Scenario) -> list[tuple[float, float, float, float, float]]:
    """All wall boxes (x_min, y_min, x_max, y_max, height): the arena boundary and the scenario's own."""
    hx, hy, t, h = *scenario.half_extent, WALL_THICKNESS_M, scenario.wall_height_m
    boundary = [
        (-hx - t, -hy - t, hx + t, -hy, h),
        (-hx - t, hy, hx + t, hy + t, h),
        (-hx - t, -hy, -hx, hy, h),
        (hx, -hy, hx + t, hy, h),
    ]
    return boundary + list(scenario.walls)


def build_mjcf(scenario: Scenario, max_obstacles: int, rgb: D435Config | None = None) -> str:
    """MJCF text of the world; the camera on the robot has the D435 colour intrinsics (square pixels)."""
    rgb = rgb or D435Config(width=640, height=480)
    hx, hy = scenario.half_extent
    obs = scenario.obstacles
    walls = "\n".join(
        f'<geom name="wall{i}" type="box" pos="{(x0 + x1) / 2} {(y0 + y1) / 2} {h / 2}" '
        f'size="{(x1 - x0) / 2} {(y1 - y0) / 2} {h / 2}" material="wall" group="1"/>'
        for i, (x0, y0, x1, y1, h) in enumerate(arena_walls(scenario))
    )
    bodies = []
    for i in range(max_obstacles):
        colour = PEDESTRIAN_COLOURS[i % len(PEDESTRIAN_COLOURS)] if scenario.pedestrian else OBJECT_COLOUR
        bodies.append(
            f'<body name="obstacle{i}" mocap="true" pos="{PARK_XY + 3 * i} {PARK_XY} 0">'
            f'<geom name="obstacle{i}" type="cylinder" size="{obs.radius_m} {obs.height_m / 2}" '
            f'pos="0 0 {obs.height_m / 2}" rgba="{colour[0]} {colour[1]} {colour[2]} 1" group="2"/></body>'
        )
    cam_fovy = rgb.vfov_deg
    return f"""
<mujoco model="sanav_{scenario.name}">
  <statistic extent="{max(hx, hy) * 2:.2f}" center="0 0 0.5"/>
  <option timestep="{PHYSICS_TIMESTEP_S}" integrator="implicitfast" gravity="0 0 -9.81"/>
  <visual><global offwidth="1280" offheight="960"/><quality shadowsize="1024"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5"/></visual>
  <asset>
    <texture type="skybox" builtin="gradient" rgb1="0.75 0.8 0.88" rgb2="0.95 0.95 0.95" width="32" height="32"/>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.55 0.55 0.55" rgb2="0.5 0.5 0.5" width="64" height="64"/>
    <material name="floor" texture="grid" texrepeat="{hx * 2} {hy * 2}" reflectance="0"/>
    <material name="wall" rgba="0.85 0.85 0.82 1"/>
    <mesh name="cone" vertex="{_cone_vertices(TARGET_BASE_RADIUS_M, TARGET_HEIGHT_M)}"/>
  </asset>
  <worldbody>
    <light pos="0 0 6" dir="0 0 -1" diffuse="0.6 0.6 0.6" castshadow="false"/>
    <geom name="floor" type="plane" size="{hx + 1} {hy + 1} 0.1" material="floor" contype="0" conaffinity="0"
          group="0"/>
    {walls}
    <body name="target" mocap="true" pos="0 0 0">
      <geom name="target" type="mesh" mesh="cone" rgba="1.0 0.4 0.0 1" group="3"/>
    </body>
    {"".join(bodies)}
    <body name="robot" pos="0 0 0">
      <joint name="x" type="slide" axis="1 0 0" damping="0"/>
      <joint name="y" type="slide" axis="0 1 0" damping="0"/>
      <joint name="yaw" type="hinge" axis="0 0 1" damping="0"/>
      <geom name="base" type="cylinder" size="{FOOTPRINT_RADIUS_M} 0.07" pos="0 0 0.08" mass="1.0"
            rgba="0.15 0.15 0.15 1" group="4"/>
      <geom name="camera_body" type="box" size="0.0125 0.045 0.0125" pos="{CAMERA_FORWARD_M} 0 {CAMERA_HEIGHT_M}"
            rgba="0.6 0.6 0.6 1" contype="0" conaffinity="0" group="4" mass="0.07"/>
      <camera name="d435" pos="{CAMERA_FORWARD_M} 0 {CAMERA_HEIGHT_M}" xyaxes="0 -1 0 0 0 1"
              fovy="{cam_fovy:.4f}"/>
    </body>
    <camera name="top" pos="0 0 {max(hx, hy) * 2.4:.2f}" xyaxes="1 0 0 0 1 0" fovy="45"/>
  </worldbody>
  <actuator>
    <velocity name="vx" joint="x" kv="100" forcerange="-30 30"/>
    <velocity name="vy" joint="y" kv="100" forcerange="-30 30"/>
    <velocity name="wz" joint="yaw" kv="0.6" forcerange="-3 3"/>
  </actuator>
</mujoco>
"""


class World:
    """One MuJoCo world and the robot's command tracking; sensors read it through `sim.sensors`."""

    def __init__(self, scenario: Scenario, max_obstacles: int | None = None, config: WorldConfig | None = None):
        self.scenario = scenario
        self.config = config or WorldConfig()
        self.max_obstacles = scenario.obstacles.count if max_obstacles is None else max_obstacles
        self.model = mujoco.MjModel.from_xml_string(build_mjcf(scenario, self.max_obstacles))
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.robot_body = m.body("robot").id
        self.target_mocap = m.body_mocapid[m.body("target").id]
        self.obstacle_mocap = np.array(
            [m.body_mocapid[m.body(f"obstacle{i}").id] for i in range(self.max_obstacles)], dtype=int
        )
        self.qpos_adr = np.array([m.joint(j).qposadr[0] for j in ("x", "y", "yaw")])
        self.qvel_adr = np.array([m.joint(j).dofadr[0] for j in ("x", "y", "yaw")])
        self.geom_label = np.zeros(m.ngeom, dtype=np.int8)
        self.geom_label[m.geom_group == 0] = LABEL_FLOOR
        self.geom_label[m.geom_group == 1] = LABEL_WALL
        self.geom_label[m.geom_group == 2] = LABEL_OBSTACLE
        self.geom_label[m.geom_group == 3] = LABEL_TARGET
        self.walls = np.array(arena_walls(scenario), dtype=float)
        self.substeps = round(CONTROL_PERIOD_S / PHYSICS_TIMESTEP_S)
        self.active_obstacles = 0
        self.obstacle_xy = np.zeros((0, 2))
        self.obstacle_radius = scenario.obstacles.radius_m
        self.target_xy = np.zeros(2)
        self.command = np.zeros(2)  # (v, w) the base is tracking after acceleration limits
        self.pending: list[np.ndarray] = []  # commands waiting out the actuation latency
        self.time_s = 0.0
        self._renderer: dict[tuple[int, int], mujoco.Renderer] = {}
        self._scene: PrismScene | None = None
        self._rays_cache: dict[tuple, CameraRays] = {}
        self._painters: dict[tuple, Any] = {}  # sim.prism_colour.ColourPainter per camera

    # -- episode ---------------------------------------------------------------------------------------
    def reset(self, layout: Layout) -> None:
        """Place everything for a new episode and zero all velocities."""
        mujoco.mj_resetData(self.model, self.data)
        self.place(layout)
        self._scene = None
        self.data.mocap_pos[self.target_mocap] = [*self.target_xy, 0.0]
        parked = np.stack(
            [PARK_XY + 3 * np.arange(self.max_obstacles), np.full(self.max_obstacles, PARK_XY)], -1
        )
        self.data.mocap_pos[self.obstacle_mocap, :2] = parked
        self._place_obstacles(self.obstacle_xy)
        self.command[:] = 0.0
        self.pending = []
        self.time_s = 0.0
        mujoco.mj_forward(self.model, self.data)

    def place(self, layout: Layout) -> None:
        """Put robot, target and obstacles where `layout` says, and nothing else: what a world that only renders
        analytically (the sim camera's) needs each frame, without `reset`'s physics reset and `mj_forward`."""
        count = len(layout.obstacle_xy)
        if count > self.max_obstacles:
            raise ValueError(f"layout has {count} obstacles, the world was built for {self.max_obstacles}")
        self.data.qpos[self.qpos_adr] = [layout.robot_xy[0], layout.robot_xy[1], layout.robot_yaw]
        self.target_xy = np.asarray(layout.target_xy, dtype=float).copy()
        self.active_obstacles = count  # `_prism_scene` rebuilds on a new count, else moves its cylinders
        self.obstacle_xy = np.asarray(layout.obstacle_xy, dtype=float).copy()

    def _place_obstacles(self, xy: np.ndarray) -> None:
        if self.active_obstacles:
            self.data.mocap_pos[self.obstacle_mocap[: self.active_obstacles], :2] = xy

    # -- state ------------------------------------------------------------------------------------------
    @property
    def robot_pose(self) -> np.ndarray:
        """(x, y, yaw) of the base centre."""
        return self.data.qpos[self.qpos_adr].copy()

    @property
    def robot_twist(self) -> np.ndarray:
        """True (v forward, v lateral, w) in the robot frame."""
        x_dot, y_dot, w = self.data.qvel[self.qvel_adr]
        yaw = self.data.qpos[self.qpos_adr[2]]
        c, s = math.cos(yaw), math.sin(yaw)
        return np.array([c * x_dot + s * y_dot, -s * x_dot + c * y_dot, w])

    def camera_pose(self) -> tuple[np.ndarray, float]:
        """Camera optical centre (x, y, z) and yaw."""
        x, y, yaw = self.robot_pose
        return np.array([x + CAMERA_FORWARD_M * math.cos(yaw), y + CAMERA_FORWARD_M * math.sin(yaw), CAMERA_HEIGHT_M]), yaw

    def gaps(self) -> Gaps:
        """Footprint-to-surface gaps, exact for circles and axis-aligned boxes."""
        xy = self.data.qpos[self.qpos_adr[:2]]
        target = float(np.hypot(*(self.target_xy - xy))) - TARGET_BASE_RADIUS_M - FOOTPRINT_RADIUS_M
        if self.active_obstacles:
            d = np.hypot(*(self.obstacle_xy - xy).T) - self.obstacle_radius - FOOTPRINT_RADIUS_M
            obstacle = float(d.min())
        else:
            obstacle = math.inf
        w = self.walls
        dx = np.maximum(np.maximum(w[:, 0] - xy[0], xy[0] - w[:, 2]), 0.0)
        dy = np.maximum(np.maximum(w[:, 1] - xy[1], xy[1] - w[:, 3]), 0.0)
        wall = float(np.hypot(dx, dy).min()) - FOOTPRINT_RADIUS_M
        return Gaps(target=target, obstacle=obstacle, wall=wall)

    # -- stepping ---------------------------------------------------------------------------------------
    def step(self, action: np.ndarray, obstacle_xy: np.ndarray) -> None:
        """Track (v, w) for one control period while obstacles move linearly to `obstacle_xy`."""
        cfg = self.config
        target_cmd = np.array(
            [np.clip(action[0], V_MIN_MPS, V_MAX_MPS), np.clip(action[1], -W_MAX_RADPS, W_MAX_RADPS)]
        )
        # Latency in physics steps: the first `late` substeps of this period still track the command of
        # `periods + 1` periods ago, the rest the one of `periods` ago (zero before the episode had any).
        periods, late = divmod(round(cfg.actuation_latency_s / PHYSICS_TIMESTEP_S), self.substeps)
        self.pending.append(target_cmd)
        del self.pending[: max(0, len(self.pending) - (periods + 2))]
        issued = [np.zeros(2)] * (periods + 2 - len(self.pending)) + self.pending  # oldest first
        target_cmd, previous_cmd = issued[-1 - periods], issued[-2 - periods]
        h = PHYSICS_TIMESTEP_S
        dv_max, dw_max = cfg.accel.linear_mps2 * h, cfg.accel.angular_radps2 * h
        start = self.obstacle_xy
        qpos, ctrl = self.data.qpos, self.data.ctrl
        yaw_adr = int(self.qpos_adr[2])
        v, w = float(self.command[0]), float(self.command[1])
        for k in range(1, self.substeps + 1):
            goal = previous_cmd if k <= late else target_cmd
            v_goal, w_goal = float(goal[0]), float(goal[1])
            # Scalar maths in plain Python: numpy's per-call overhead dominates at this size.
            v += min(max(v_goal - v, -dv_max), dv_max)
            w += min(max(w_goal - w, -dw_max), dw_max)
            yaw = qpos[yaw_adr]
            ctrl[0] = v * math.cos(yaw)
            ctrl[1] = v * math.sin(yaw)
            ctrl[2] = w
            if self.active_obstacles:
                self._place_obstacles(start + (obstacle_xy - start) * (k / self.substeps))
            mujoco.mj_step(self.model, self.data)
        self.command[0], self.command[1] = v, w
        self.obstacle_xy = np.asarray(obstacle_xy, dtype=float).copy()
        self.time_s += CONTROL_PERIOD_S

    # -- sensors ----------------------------------------------------------------------------------------
    def wheel_speeds(self, rng: np.random.Generator | None) -> np.ndarray:
        """Left and right wheel angular speeds (rad/s) the encoders would report, with noise."""
        v, _lat, w = self.robot_twist
        left = (v - w * WHEEL_SEPARATION_M / 2) / WHEEL_RADIUS_M
        right = (v + w * WHEEL_SEPARATION_M / 2) / WHEEL_RADIUS_M
        speeds = np.array([left, right])
        if rng is not None and self.config.odometry_noise > 0:
            speeds = speeds * (1.0 + rng.normal(0.0, self.config.odometry_noise, 2))
        return speeds

    def ultrasonic_range(self, rng: np.random.Generator | None) -> float | None:
        """Front ranger: nearest echo in a 15 deg half-angle cone, metres; None means "no echo"."""
        x, y, yaw = self.robot_pose
        # Cast from just inside the footprint so a touching surface still echoes, then measure from its edge.
        inset = 0.02
        reach = ULTRASONIC_FORWARD_M - inset
        origin = np.array([x + reach * math.cos(yaw), y + reach * math.sin(yaw), ULTRASONIC_HEIGHT_M])
        dirs = _ultrasonic_directions(yaw)
        geomid = np.zeros(len(dirs), np.int32)
        dist = np.zeros(len(dirs))
        group = np.array([0, 1, 1, 1, 0, 0], np.uint8)  # walls, obstacles, target; not floor, not robot
        mujoco.mj_multiRay(
            self.model, self.data, origin, dirs.ravel(), group, 1, self.robot_body, geomid, dist, None,
            len(dirs), ULTRASONIC_MAX_M,
        )
        hits = dist[geomid >= 0]
        if hits.size == 0:
            return None
        reading = float(hits.min()) - inset
        if rng is not None and self.config.ultrasonic_noise_m > 0:
            reading += float(rng.normal(0.0, self.config.ultrasonic_noise_m))
        if reading > ULTRASONIC_MAX_M:
            return None
        return max(reading, ULTRASONIC_MIN_M)

    def _rays(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        cam, yaw = self.camera_pose()
        uu, vv = np.meshgrid(u, v)
        c, s = math.cos(yaw), math.sin(yaw)
        # camera z (forward) = (c, s, 0); camera x (right) = (s, -c, 0); camera y (down) = (0, 0, -1)
        return cam, np.stack([c + uu * s, s - uu * c, -vv], -1).reshape(-1, 3)

    def raycast_grid(
        self, u: np.ndarray, v: np.ndarray, max_range_m: float, groups: tuple[int, ...] = (0, 1, 2, 3)
    ) -> tuple[np.ndarray, np.ndarray]:
        """One `mj_multiRay` over the pixel grid u (W,) x v (H,) in normalised image coordinates.

        Returns (z-depth, inf = no hit; label map), both (H, W). With unnormalised camera-frame directions
        (u, v, 1) the returned distance is already z-depth.
        """
        cam, dirs = self._rays(u, v)
        n = len(dirs)
        geomid = np.zeros(n, np.int32)
        dist = np.zeros(n)
        group = np.zeros(6, np.uint8)
        group[list(groups)] = 1
        mujoco.mj_multiRay(
            self.model, self.data, cam, dirs.ravel(), group, 1, self.robot_body, geomid, dist, None, n, max_range_m
        )
        hit = geomid >= 0
        shape = (len(v), len(u))
        depth = np.where(hit & (dist >= 0), dist, np.inf).reshape(shape)
        label = np.where(hit, self.geom_label[np.maximum(geomid, 0)], LABEL_NONE).astype(np.int8).reshape(shape)
        return depth, label

    def raycast_depth(
        self, camera: D435Config, groups: tuple[int, ...] = (0, 1, 2, 3)
    ) -> tuple[np.ndarray, np.ndarray]:
        """Reference depth of a whole frame: (z-depth, inf = no hit; label map)."""
        return self.raycast_grid(*camera.ray_grid(), camera.max_z_m * 2.0, groups)

    def depth_rays(self, u: np.ndarray, v: np.ndarray, max_range_m: float) -> np.ndarray:
        """Clean z-depth for a pixel grid: reads the target's depth at the D435's full resolution inside the
        detected box, as the robot does, without rendering the whole full-resolution frame."""
        return self.raycast_grid(u, v, max_range_m)[0]

    def depth_frame(self, camera: D435Config, backend: str = "mujoco") -> tuple[np.ndarray, np.ndarray, float]:
        """Clean z-depth (inf = no hit), label map, and the fraction of the target's pixels not occluded."""
        if backend == "prism":
            return self._prism_depth(camera)
        if backend != "mujoco":
            raise ValueError(f"depth backend {backend!r}: expected 'prism' or 'mujoco'")
        depth, label = self.raycast_depth(camera)
        visible = int(np.count_nonzero(label == LABEL_TARGET))
        _, alone = self.raycast_depth(camera, groups=(3,))
        unoccluded = int(np.count_nonzero(alone == LABEL_TARGET))
        return depth, label, (visible / unoccluded if unoccluded else 0.0)

    def _prism_scene(self) -> PrismScene:
        """The analytic renderer's view of this world, rebuilt when the obstacle count changes."""
        scene = self._scene
        if scene is None or len(scene.cyl_xy) != self.active_obstacles:
            n = self.active_obstacles
            obs = self.scenario.obstacles
            walls = self.walls
            scene = PrismScene(
                cyl_xy=self.obstacle_xy[:n].copy(),
                cyl_radius=np.full(n, obs.radius_m),
                cyl_height=np.full(n, obs.height_m),
                cyl_label=np.full(n, LABEL_OBSTACLE, np.int8),
                box_min=walls[:, 0:2],
                box_max=walls[:, 2:4],
                box_height=walls[:, 4],
                box_label=np.full(len(walls), LABEL_WALL, np.int8),
                cone=TargetCone(self.target_xy.copy(), TARGET_BASE_RADIUS_M, TARGET_HEIGHT_M, LABEL_TARGET),
                floor_label=LABEL_FLOOR,
            )
            self._scene = scene
        scene.cyl_xy[:] = self.obstacle_xy[: self.active_obstacles]
        scene.cone.base_xy[:] = self.target_xy
        return scene

    def _prism_depth(self, camera: D435Config) -> tuple[np.ndarray, np.ndarray, float]:
        cam, yaw = self.camera_pose()
        frame = render_depth(self._prism_scene(), cam, yaw, self._camera_rays(camera), camera.max_z_m * 2.0)
        unoccluded = frame.target_pixels_unoccluded
        return frame.depth, frame.label, (frame.target_pixels_visible / unoccluded if unoccluded else 0.0)

    def paint_colour(self, camera: D435Config, frame: DepthFrame | None = None) -> np.ndarray:
        """The analytic colour image; of `frame` when given (`camera_geometry`'s), else of a fresh render.

        It reads the MuJoCo state and touches only the colour painters' cache and the analytic scene (which it
        refreshes with the same positions `camera_geometry` wrote), so one other thread may run it while the
        caller applies the depth model to the same frame."""
        from sim.prism_colour import ColourPainter

        key = (camera.width, camera.height, camera.hfov_deg)
        painter = self._painters.get(key)
        if painter is None:
            painter = self._painters[key] = ColourPainter(self._camera_rays(camera))
        cam, yaw = self.camera_pose()
        scene = self._prism_scene()
        if frame is None:
            frame = render_depth(scene, cam, yaw, painter.rays, camera.max_z_m * 2.0, with_index=True)
        palette = np.array(PEDESTRIAN_COLOURS if self.scenario.pedestrian else [OBJECT_COLOUR], float)
        return painter.paint(scene, frame, cam, yaw, palette, (LABEL_FLOOR, LABEL_WALL, LABEL_OBSTACLE, LABEL_TARGET))

    def camera_frames(self, camera: D435Config) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """Colour, clean z-depth, labels and the target's visible fraction from one analytic render (the sim
        camera's fast path: colour and depth share the geometry)."""
        frame = self.camera_geometry(camera)
        rgb = self.paint_colour(camera, frame)
        unoccluded = frame.target_pixels_unoccluded
        return rgb, frame.depth, frame.label, (frame.target_pixels_visible / unoccluded if unoccluded else 0.0)

    def camera_geometry(self, camera: D435Config) -> DepthFrame:
        """The analytic render colour and depth share: z-depth, labels and which cylinder each pixel meets."""
        cam, yaw = self.camera_pose()
        return render_depth(self._prism_scene(), cam, yaw, self._camera_rays(camera), camera.max_z_m * 2.0,
                            with_index=True)

    def _camera_rays(self, camera: D435Config) -> CameraRays:
        key = (camera.width, camera.height, camera.hfov_deg)
        rays = self._rays_cache.get(key)
        if rays is None:
            rays = self._rays_cache[key] = CameraRays(*camera.ray_grid())
        return rays

    def render_rgb(self, width: int = 640, height: int = 480, camera: str = "d435", backend: str = "mujoco") -> np.ndarray:
        """Colour image; the d435 camera has the D435 colour HFOV.

        backend "mujoco": MuJoCo's renderer (EGL), the reference and the only one for the top view; "prism":
        painted from the analytic renderer's labels (sim/prism_colour.py), a few ms instead of 40-60.
        """
        if backend == "prism":
            if camera != "d435":
                raise ValueError("the prism colour backend renders the d435 camera only")
            return self.paint_colour(D435Config(width=width, height=height))
        if backend != "mujoco":
            raise ValueError(f"colour backend {backend!r}: expected 'mujoco' or 'prism'")
        # After mj_step the frame positions are those from before its integration (one physics step old):
        # bring them up to qpos, which the analytic renderer and every gap use.
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)
        key = (width, height)
        if key not in self._renderer:
            self._renderer[key] = mujoco.Renderer(self.model, height, width)
        renderer = self._renderer[key]
        option = mujoco.MjvOption()
        option.geomgroup[:] = 1
        if camera == "d435":
            option.geomgroup[4] = 0  # the robot's own body is not in its camera's view
            cam = mujoco.MjvCamera()
            cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
            cam.fixedcamid = self.model.camera("d435").id
            # The model's fovy was built for 640x480; set it for this aspect ratio (HFOV stays 69.4 deg).
            fovy = D435Config(width=width, height=height).vfov_deg
            self.model.cam_fovy[cam.fixedcamid] = fovy
            renderer.update_scene(self.data, camera=cam, scene_option=option)
        else:
            renderer.update_scene(self.data, camera=camera, scene_option=option)
        return renderer.render().copy()

    def close(self) -> None:
        for renderer in self._renderer.values():
            renderer.close()
        self._renderer.clear()


def _ultrasonic_directions(yaw: float) -> np.ndarray:
    """Nine rays: the axis and two rings, at 0, half and full half-angle, in the horizontal and vertical."""
    half = math.radians(ULTRASONIC_HALF_ANGLE_DEG)
    pairs = [(0.0, 0.0)]
    for scale in (0.5, 1.0):
        for a in (0.0, math.pi / 2, math.pi, 3 * math.pi / 2):
            pairs.append((scale * half * math.cos(a), scale * half * math.sin(a)))
    out = []
    for az, el in pairs:
        heading = yaw + az
        out.append([math.cos(heading) * math.cos(el), math.sin(heading) * math.cos(el), math.sin(el)])
    return np.array(out)
