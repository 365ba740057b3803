"""How far the robot's footprint is from the target cone, when the camera can no longer tell.

The 15 cm success rule needs the footprint-to-cone gap, but the D435 reports no depth nearer than its MinZ
(about 0.17 m at 848x480, 0.28 m at 1280x720, measured from the camera, which sits 0.055 m behind the
footprint's front edge). So the estimate fuses three things, none of which is enough alone:

1. the last valid target depth (z-depth camera -> cone surface) and the target's image position, turned into a
   point in the odometry frame at the pose the robot had when the frame was captured;
2. wheel odometry since that reading, which carries the point into the robot's current frame
   ("depth + odometry" estimate);
3. the ultrasonic range, which is directly the gap straight ahead (the ranger sits on the footprint's front
   edge), but measures the gap to *whatever* is ahead. It is taken as the target's gap only while the target
   is centred ahead *and* the range agrees with the depth + odometry estimate; a pedestrian or a short
   cylinder in front of the cone reads nearer than the cone and is not mistaken for it.

Pure: no clock, no I/O. Every update carries its timestamp (seconds, one monotonic clock).
"""

from __future__ import annotations

import bisect
import enum
import math
from dataclasses import dataclass

from robot.platform import CAMERA_FORWARD_M, FOOTPRINT_RADIUS_M, ULTRASONIC_FORWARD_M

D435_COLOUR_HFOV_DEG = 69.4
"""Horizontal FOV of the colour stream the detector runs on (D435 datasheet; also sim/d435.py)."""


@dataclass(frozen=True)
class SuccessEstimatorConfig:
    """Geometry and trust limits of the target-gap estimate (ours unless a datasheet is named)."""

    camera_forward_m: float = CAMERA_FORWARD_M
    footprint_radius_m: float = FOOTPRINT_RADIUS_M
    ultrasonic_forward_m: float = ULTRASONIC_FORWARD_M
    camera_hfov_deg: float = D435_COLOUR_HFOV_DEG
    depth_max_m: float = 10.0
    """Depths beyond this are treated as invalid (the D435 is unreliable far out)."""
    centred_bearing_max_deg: float = 10.0
    """Target within this bearing of straight ahead counts as "centred": well inside the ranger's 15 deg cone."""
    ultrasonic_agreement_m: float = 0.05
    """The ultrasonic is the target's echo only if it is within this of the depth + odometry estimate."""
    detection_fresh_s: float = 0.3
    """A detection this recent gives the target's bearing (rotated by odometry since its capture)."""
    depth_max_age_s: float = 5.0
    """A depth reading older than this is no longer propagated."""
    depth_max_travel_m: float = 1.0
    """Nor once the robot has driven this far since it (odometry error grows with distance)."""
    odometry_timeout_s: float = 0.2
    """Odometry older than this is not live: dead reckoning stops, and its speed is not reported."""
    pose_history_s: float = 2.0
    """How much odometry history is kept to look up the pose at a frame's capture time."""

    @property
    def tan_half_hfov(self) -> float:
        return math.tan(math.radians(self.camera_hfov_deg) / 2.0)


class GapSource(enum.StrEnum):
    """Where the fused target gap came from."""

    ULTRASONIC = "ultrasonic"
    DEPTH_ODOMETRY = "depth_odometry"
    NONE = "none"


@dataclass(frozen=True)
class TargetGapEstimate:
    """The fused estimate and its parts, so the simulator can report each one's error against ground truth."""

    gap_m: float | None
    """Footprint-to-target gap in metres (negative: odometry says the robot is past the surface); None: unknown."""
    source: GapSource
    depth_odometry_gap_m: float | None
    """The depth + odometry estimate alone, when it is still trusted."""
    ultrasonic_is_target: bool
    """True when the ultrasonic echo was attributed to the target (centred and in agreement)."""
    bearing_rad: float | None
    """Target bearing from straight ahead (left positive), from a fresh detection or the propagated point."""
    depth_age_s: float | None
    travel_since_depth_m: float | None


@dataclass(frozen=True)
class _Pose:
    stamp: float
    x: float
    y: float
    yaw: float
    path_m: float
    """Distance driven since the estimator started: the dead-reckoning budget is spent from this."""


def target_point_in_base(depth_m: float, u: float, config: SuccessEstimatorConfig) -> tuple[float, float]:
    """The seen cone-surface point in the base frame (x forward, y left) from z-depth and image position.

    `u` is the detection's horizontal image position in [-1, 1], 0 at the centre and +1 at the right edge
    (sim/observation.py), so the normalised ray is (u * tan(HFOV/2), 1) and the lateral offset is
    -u * tan(HFOV/2) * z (image right is the robot's right, -y).
    """
    return config.camera_forward_m + depth_m, -u * config.tan_half_hfov * depth_m


def footprint_gap_from_depth(depth_m: float, u: float, config: SuccessEstimatorConfig) -> float:
    """Gap from the footprint circle to the seen surface point: its distance from the base centre minus radius."""
    x, y = target_point_in_base(depth_m, u, config)
    return math.hypot(x, y) - config.footprint_radius_m


def _wrap(angle: float) -> float:
    return math.atan2(math.sin(angle), math.cos(angle))


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


class SuccessEstimator:
    """Keeps the odometry history and the last depth fix on the target; answers `estimate(now, range)`.

    Feed it one odometry form: poses (`update_odometry_pose`) or twists (`update_odometry_twist`, integrated
    here). Update methods return False for input they reject (NaN, time going backwards) and change nothing.
    """

    def __init__(self, config: SuccessEstimatorConfig | None = None) -> None:
        self.config = config or SuccessEstimatorConfig()
        self._poses: list[_Pose] = []
        self._speed_mps = 0.0
        self._anchor: tuple[float, float, float, float] | None = None
        """(stamp, x, y, path_m) of the target surface point in the odometry frame at its capture."""
        self._anchor_has_odometry = False
        self._bearing_fix: tuple[float, float, float | None] | None = None
        """(stamp, bearing_rad, odometry yaw at capture or None) of the last visible detection."""

    # -- odometry ------------------------------------------------------------------------------------------
    def update_odometry_pose(self, stamp: float, x: float, y: float, yaw: float) -> bool:
        """Wheel-odometry pose (odometry frame). Speed is derived from consecutive poses."""
        if not _finite(stamp, x, y, yaw):
            return False
        last = self._poses[-1] if self._poses else None
        if last is not None and stamp < last.stamp:
            return False
        path = last.path_m if last is not None else 0.0
        if last is not None:
            dx, dy = x - last.x, y - last.y
            path += math.hypot(dx, dy)
            dt = stamp - last.stamp
            if dt > 0.0:
                self._speed_mps = (dx * math.cos(last.yaw) + dy * math.sin(last.yaw)) / dt
        self._append(_Pose(stamp, x, y, _wrap(yaw), path))
        return True

    def update_odometry_twist(self, stamp: float, v_mps: float, w_radps: float) -> bool:
        """Wheel-odometry twist, integrated as an arc over the interval that ends at `stamp`.

        The twist reported at `stamp` is what the encoders measured since the previous report, so it is
        applied to that interval (not held from the previous message).
        """
        if not _finite(stamp, v_mps, w_radps):
            return False
        last = self._poses[-1] if self._poses else _Pose(stamp, 0.0, 0.0, 0.0, 0.0)
        if stamp < last.stamp:
            return False
        dt = stamp - last.stamp
        if abs(w_radps) > 1e-9:
            radius = v_mps / w_radps
            yaw = last.yaw + w_radps * dt
            x = last.x + radius * (math.sin(yaw) - math.sin(last.yaw))
            y = last.y - radius * (math.cos(yaw) - math.cos(last.yaw))
        else:
            yaw = last.yaw
            x = last.x + v_mps * dt * math.cos(yaw)
            y = last.y + v_mps * dt * math.sin(yaw)
        self._speed_mps = v_mps
        self._append(_Pose(stamp, x, y, _wrap(yaw), last.path_m + abs(v_mps) * dt))
        return True

    def _append(self, pose: _Pose) -> None:
        self._poses.append(pose)
        horizon = pose.stamp - self.config.pose_history_s
        drop = bisect.bisect_left(self._poses, horizon, key=lambda p: p.stamp)
        # Keep one pose at or before the horizon so lookups just inside it can still interpolate.
        if drop > 1:
            del self._poses[: drop - 1]

    def _odometry_live(self, now: float) -> bool:
        return bool(self._poses) and now - self._poses[-1].stamp <= self.config.odometry_timeout_s

    def forward_speed(self, now: float) -> float | None:
        """Forward speed from odometry, or None when odometry is not live."""
        return self._speed_mps if self._odometry_live(now) else None

    def _pose_at(self, stamp: float) -> _Pose | None:
        """Odometry pose at `stamp`, interpolated; clamped to the ends of the history (no extrapolation)."""
        if not self._poses:
            return None
        i = bisect.bisect_left(self._poses, stamp, key=lambda p: p.stamp)
        if i == 0:
            return self._poses[0]
        if i == len(self._poses):
            return self._poses[-1]
        a, b = self._poses[i - 1], self._poses[i]
        f = (stamp - a.stamp) / (b.stamp - a.stamp) if b.stamp > a.stamp else 1.0
        return _Pose(
            stamp,
            a.x + f * (b.x - a.x),
            a.y + f * (b.y - a.y),
            _wrap(a.yaw + f * _wrap(b.yaw - a.yaw)),
            a.path_m + f * (b.path_m - a.path_m),
        )

    # -- target --------------------------------------------------------------------------------------------
    def update_target(self, stamp: float, visible: bool, u: float = 0.0, depth_m: float = 0.0) -> bool:
        """A detection captured at `stamp`: visibility, image position u in [-1, 1], z-depth (0 = no data).

        A visible detection refreshes the target's bearing; one with a valid depth also becomes the new
        anchor for dead reckoning. Not-visible detections change nothing: losing sight of the cone at close
        range is expected, and the anchor keeps the estimate going.
        """
        if not visible:
            return math.isfinite(stamp)
        if not _finite(stamp, u) or abs(u) > 1.0:
            return False
        pose = self._pose_at(stamp)
        yaw = pose.yaw if pose is not None else None
        self._bearing_fix = (stamp, math.atan(-u * self.config.tan_half_hfov), yaw)
        if not (math.isfinite(depth_m) and 0.0 < depth_m <= self.config.depth_max_m):
            return True
        bx, by = target_point_in_base(depth_m, u, self.config)
        if pose is None:
            pose = _Pose(stamp, 0.0, 0.0, 0.0, 0.0)
        c, s = math.cos(pose.yaw), math.sin(pose.yaw)
        self._anchor = (stamp, pose.x + c * bx - s * by, pose.y + s * bx + c * by, pose.path_m)
        self._anchor_has_odometry = bool(self._poses)
        return True

    def forget_target(self) -> None:
        """New episode, new target: drop the depth anchor and the bearing (odometry history stays)."""
        self._anchor = None
        self._bearing_fix = None

    # -- the estimate --------------------------------------------------------------------------------------
    def _depth_odometry(self, now: float) -> tuple[float, float, float, float] | None:
        """(gap, bearing from the ranger, age, travel) of the propagated anchor, or None if not trusted."""
        if self._anchor is None:
            return None
        cfg = self.config
        stamp, px, py, path_then = self._anchor
        age = now - stamp
        live = self._odometry_live(now) and self._anchor_has_odometry
        # Dead reckoning needs live odometry; without it a reading is trusted only while it is fresh.
        if age > cfg.depth_max_age_s or (not live and age > cfg.odometry_timeout_s):
            return None
        pose = self._poses[-1] if live else None
        if pose is None:
            rx, ry, travel = px, py, 0.0
            if self._anchor_has_odometry:
                # Anchored in the odometry frame but odometry has gone quiet: use the pose at the anchor.
                anchor_pose = self._pose_at(stamp)
                assert anchor_pose is not None
                dx, dy = px - anchor_pose.x, py - anchor_pose.y
                c, s = math.cos(anchor_pose.yaw), math.sin(anchor_pose.yaw)
                rx, ry = c * dx + s * dy, -s * dx + c * dy
        else:
            travel = pose.path_m - path_then
            if travel > cfg.depth_max_travel_m:
                return None
            dx, dy = px - pose.x, py - pose.y
            c, s = math.cos(pose.yaw), math.sin(pose.yaw)
            rx, ry = c * dx + s * dy, -s * dx + c * dy
        gap = math.hypot(rx, ry) - cfg.footprint_radius_m
        bearing = math.atan2(ry, rx - cfg.ultrasonic_forward_m)
        return gap, bearing, age, travel

    def _fresh_bearing(self, now: float) -> float | None:
        """Bearing of the last visible detection, turned by the odometry yaw change since its capture."""
        if self._bearing_fix is None:
            return None
        stamp, bearing, yaw_then = self._bearing_fix
        if now - stamp > self.config.detection_fresh_s:
            return None
        if self._poses and yaw_then is not None:
            bearing -= _wrap(self._poses[-1].yaw - yaw_then)
        return _wrap(bearing)

    def estimate(self, now: float, ultrasonic_gap_m: float | None) -> TargetGapEstimate:
        """The fused target gap at `now`, given the current ultrasonic range (None: no fresh reading/no echo).

        Rule: the ultrasonic is the target's gap when the target is centred ahead (|bearing| within
        `centred_bearing_max_deg`) and the range agrees with the depth + odometry estimate within
        `ultrasonic_agreement_m`; then it wins, being a direct measurement. Otherwise the depth + odometry
        estimate, while trusted. Without any trusted depth fix there is no estimate: an echo ahead cannot be
        told from an obstacle in front of the cone.
        """
        cfg = self.config
        propagated = self._depth_odometry(now)
        bearing = self._fresh_bearing(now)
        if bearing is None and propagated is not None:
            bearing = propagated[1]
        if propagated is None:
            return TargetGapEstimate(None, GapSource.NONE, None, False, bearing, None, None)
        gap, _, age, travel = propagated
        centred = bearing is not None and abs(bearing) <= math.radians(cfg.centred_bearing_max_deg)
        echo_is_target = (
            centred
            and ultrasonic_gap_m is not None
            and math.isfinite(ultrasonic_gap_m)
            and abs(ultrasonic_gap_m - gap) <= cfg.ultrasonic_agreement_m
        )
        if echo_is_target:
            assert ultrasonic_gap_m is not None
            return TargetGapEstimate(ultrasonic_gap_m, GapSource.ULTRASONIC, gap, True, bearing, age, travel)
        return TargetGapEstimate(gap, GapSource.DEPTH_ODOMETRY, gap, False, bearing, age, travel)
