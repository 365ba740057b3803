"""The fused target-gap estimator: geometry by hand, dead reckoning, and when the ultrasonic is the cone."""

from __future__ import annotations

import math

import pytest

from robot.platform import CAMERA_FORWARD_M, FOOTPRINT_RADIUS_M
from safety.success_estimator import (
    GapSource,
    SuccessEstimator,
    SuccessEstimatorConfig,
    footprint_gap_from_depth,
    target_point_in_base,
)

CFG = SuccessEstimatorConfig()
CAMERA_TO_EDGE = FOOTPRINT_RADIUS_M - CAMERA_FORWARD_M  # 0.055 m: the camera sits behind the front edge


def drive_straight(
    est: SuccessEstimator, t0: float, t1: float, v: float, w: float = 0.0, dt: float = 0.02
) -> float:
    """Feed twist odometry at 50 Hz from t0 (exclusive) to t1; returns the last stamp."""
    n = round((t1 - t0) / dt)
    t = t0
    for k in range(1, n + 1):
        t = t0 + k * dt
        assert est.update_odometry_twist(t, v, w)
    return t


def test_depth_straight_ahead_converts_to_footprint_gap():
    # Camera 0.05 m ahead of the base centre, footprint radius 0.105 m: gap = z - 0.055 m.
    assert footprint_gap_from_depth(0.5, 0.0, CFG) == pytest.approx(0.5 - 0.055)
    assert footprint_gap_from_depth(0.205, 0.0, CFG) == pytest.approx(0.15)


def test_image_right_is_robot_right():
    x, y = target_point_in_base(2.0, 1.0, CFG)
    assert x == pytest.approx(CAMERA_FORWARD_M + 2.0)
    assert y == pytest.approx(-2.0 * math.tan(math.radians(69.4 / 2)))
    # Off-axis, the gap is the distance of the seen point minus the radius, larger than z - 0.055.
    assert footprint_gap_from_depth(2.0, 1.0, CFG) == pytest.approx(math.hypot(x, y) - FOOTPRINT_RADIUS_M)


def test_fresh_depth_without_odometry_is_trusted_only_while_fresh():
    est = SuccessEstimator()
    assert est.update_target(1.0, True, 0.0, 0.6)
    now_fresh = est.estimate(1.1, None)
    assert now_fresh.source is GapSource.DEPTH_ODOMETRY
    assert now_fresh.gap_m == pytest.approx(0.6 - CAMERA_TO_EDGE)
    # No odometry to carry it: after the odometry timeout the reading is dropped.
    assert est.estimate(1.0 + CFG.odometry_timeout_s + 0.01, None).source is GapSource.NONE


def test_twist_odometry_carries_the_depth_fix_forward():
    est = SuccessEstimator()
    est.update_odometry_twist(0.0, 0.0, 0.0)
    est.update_target(0.0, True, 0.0, 1.0)  # gap 0.945 m
    t = drive_straight(est, 0.0, 2.0, 0.3)  # 0.6 m forward
    e = est.estimate(t, None)
    assert e.source is GapSource.DEPTH_ODOMETRY
    assert e.gap_m == pytest.approx(0.945 - 0.6, abs=1e-6)
    assert e.travel_since_depth_m == pytest.approx(0.6, abs=1e-6)
    assert e.depth_age_s == pytest.approx(2.0)


def test_pose_odometry_and_a_turn_in_place_keep_the_gap_and_move_the_bearing():
    est = SuccessEstimator()
    est.update_odometry_pose(0.0, 1.0, 2.0, 0.5)
    est.update_target(0.0, True, 0.0, 1.0)
    # Turn 90 deg left in place: the circular footprint keeps its gap; the cone is now on the right.
    est.update_odometry_pose(0.1, 1.0, 2.0, 0.5 + math.pi / 2)
    e = est.estimate(0.1, 0.2)
    assert e.depth_odometry_gap_m == pytest.approx(0.945, abs=1e-9)
    assert e.bearing_rad is not None and e.bearing_rad < -math.radians(80)
    assert not e.ultrasonic_is_target  # the ranger looks elsewhere now


def test_arc_integration_matches_the_closed_form():
    est = SuccessEstimator()
    est.update_odometry_twist(0.0, 0.0, 0.0)
    est.update_target(0.0, True, 0.0, 3.0)  # seen point at (3.05, 0) in the start frame
    # A quarter circle of radius 0.5 m to the left ends at (0.5, 0.5) facing +y.
    t = drive_straight(est, 0.0, math.pi / 2 / 1.0, 0.5, 1.0, dt=math.pi / 2 / 100)
    e = est.estimate(t, None)
    rel_x, rel_y = 3.05 - 0.5, 0.0 - 0.5
    assert e.depth_odometry_gap_m == pytest.approx(math.hypot(rel_x, rel_y) - FOOTPRINT_RADIUS_M, abs=1e-6)


def test_capture_time_uses_the_pose_the_robot_had_then():
    est = SuccessEstimator()
    est.update_odometry_twist(0.0, 0.0, 0.0)
    t = drive_straight(est, 0.0, 1.0, 0.5)  # at x = 0.5 m at t = 1.0
    # The frame was captured 0.1 s ago, at x = 0.45: the cone it saw at z = 1.0 is at x = 1.5.
    est.update_target(t - 0.1, True, 0.0, 1.0)
    e = est.estimate(t, None)
    assert e.gap_m == pytest.approx(1.5 - 0.5 - FOOTPRINT_RADIUS_M, abs=1e-6)


def test_ultrasonic_is_the_target_when_centred_and_in_agreement():
    est = SuccessEstimator()
    est.update_odometry_twist(0.0, 0.0, 0.0)
    est.update_target(0.0, True, 0.0, 0.35)  # gap 0.295 m
    t = drive_straight(est, 0.0, 0.5, 0.3)  # 0.15 m on: predicted gap 0.145 m; depth now below MinZ
    est.update_target(t, True, 0.05, 0.0)  # still seen, centred, no depth
    e = est.estimate(t, 0.13)
    assert e.ultrasonic_is_target and e.source is GapSource.ULTRASONIC
    assert e.gap_m == 0.13
    assert e.depth_odometry_gap_m == pytest.approx(0.145, abs=1e-6)


def test_an_occluder_in_front_of_the_cone_is_not_the_target():
    est = SuccessEstimator()
    est.update_odometry_twist(0.0, 0.0, 0.0)
    est.update_target(0.0, True, 0.0, 0.40)  # cone gap 0.345 m
    e = est.estimate(0.02, 0.10)  # something 0.245 m nearer than the cone
    assert not e.ultrasonic_is_target
    assert e.source is GapSource.DEPTH_ODOMETRY and e.gap_m == pytest.approx(0.345)


def test_off_centre_target_does_not_claim_the_echo():
    est = SuccessEstimator()
    est.update_odometry_twist(0.0, 0.0, 0.0)
    # u = 0.6 -> bearing atan(0.6 * tan 34.7 deg) = 22.5 deg right: outside 10 deg.
    est.update_target(0.0, True, 0.6, 0.30)
    gap = est.estimate(0.0, None).depth_odometry_gap_m
    assert gap is not None
    assert not est.estimate(0.02, gap).ultrasonic_is_target


def test_a_fresh_detection_bearing_is_turned_by_odometry():
    est = SuccessEstimator()
    est.update_odometry_twist(0.0, 0.0, 0.0)
    est.update_target(0.0, True, 0.0, 0.30)
    # 0.2 s turning at 1 rad/s: the cone seen dead ahead is now 0.2 rad to the right.
    t = drive_straight(est, 0.0, 0.2, 0.0, 1.0)
    est.update_target(t - 0.2, True, 0.0, 0.0)  # the same frame's bearing, no depth
    e = est.estimate(t, None)
    assert e.bearing_rad == pytest.approx(-0.2, abs=1e-6)


def test_no_depth_fix_means_no_estimate_even_with_an_echo_dead_ahead():
    est = SuccessEstimator()
    est.update_odometry_twist(0.0, 0.0, 0.0)
    est.update_target(0.0, True, 0.0, 0.0)  # seen, centred, but never a depth
    e = est.estimate(0.02, 0.10)
    assert e.gap_m is None and e.source is GapSource.NONE and not e.ultrasonic_is_target
    assert e.bearing_rad == pytest.approx(0.0)


def test_dead_reckoning_has_an_age_and_a_distance_budget():
    est = SuccessEstimator()
    est.update_odometry_twist(0.0, 0.0, 0.0)
    est.update_target(0.0, True, 0.0, 3.0)
    t = drive_straight(est, 0.0, 3.0, 0.3)  # 0.9 m: still inside the 1.0 m budget
    assert est.estimate(t, None).source is GapSource.DEPTH_ODOMETRY
    t = drive_straight(est, t, t + 0.5, 0.3)  # 1.05 m
    assert est.estimate(t, None).source is GapSource.NONE

    est = SuccessEstimator()
    est.update_odometry_twist(0.0, 0.0, 0.0)
    est.update_target(0.0, True, 0.0, 1.0)
    t = drive_straight(est, 0.0, CFG.depth_max_age_s, 0.0)  # standing still
    assert est.estimate(t, None).source is GapSource.DEPTH_ODOMETRY
    t = drive_straight(est, t, t + 0.1, 0.0)
    assert est.estimate(t, None).source is GapSource.NONE


def test_silent_odometry_stops_dead_reckoning():
    est = SuccessEstimator()
    est.update_odometry_twist(0.0, 0.0, 0.0)
    est.update_target(0.0, True, 0.0, 1.0)
    t = drive_straight(est, 0.0, 1.0, 0.3)
    assert est.estimate(t + CFG.odometry_timeout_s, None).source is GapSource.DEPTH_ODOMETRY
    assert est.estimate(t + CFG.odometry_timeout_s + 0.01, None).source is GapSource.NONE
    assert est.forward_speed(t) == pytest.approx(0.3)
    assert est.forward_speed(t + 0.5) is None


def test_pose_odometry_reports_forward_speed():
    est = SuccessEstimator()
    est.update_odometry_pose(0.0, 0.0, 0.0, math.pi / 2)
    est.update_odometry_pose(0.1, 0.0, 0.04, math.pi / 2)
    assert est.forward_speed(0.1) == pytest.approx(0.4)


def test_forget_target_drops_the_fix():
    est = SuccessEstimator()
    est.update_target(0.0, True, 0.0, 0.5)
    est.forget_target()
    assert est.estimate(0.0, 0.4).source is GapSource.NONE


@pytest.mark.parametrize(
    ("stamp", "u", "depth"),
    [(math.nan, 0.0, 0.5), (0.0, math.nan, 0.5), (0.0, 1.5, 0.5)],
)
def test_bad_detections_are_rejected(stamp: float, u: float, depth: float):
    est = SuccessEstimator()
    assert not est.update_target(stamp, True, u, depth)
    assert est.estimate(0.0, None).source is GapSource.NONE


def test_invalid_depths_keep_the_bearing_but_not_an_anchor():
    est = SuccessEstimator()
    for depth in (0.0, -1.0, math.nan, math.inf, 50.0):
        assert est.update_target(0.0, True, 0.0, depth)
        assert est.estimate(0.0, None).source is GapSource.NONE


def test_odometry_going_backwards_is_rejected():
    est = SuccessEstimator()
    assert est.update_odometry_twist(1.0, 0.1, 0.0)
    assert not est.update_odometry_twist(0.5, 0.1, 0.0)
    assert not est.update_odometry_pose(0.5, 0.0, 0.0, 0.0)
    assert not est.update_odometry_twist(2.0, math.nan, 0.0)
