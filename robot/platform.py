"""The physical robot every part of sanav agrees on: TurtleBot3 Burger base, D435 camera, front ranger.

Simulator, policy, safety supervisor and drivers import these numbers from here so that a change to the
hardware is a change in one place.
"""

from __future__ import annotations

from dataclasses import dataclass

# TurtleBot3 Burger geometry (ROBOTIS e-manual).
WHEEL_RADIUS_M = 0.033
WHEEL_SEPARATION_M = 0.160
FOOTPRINT_RADIUS_M = 0.105

# Action space of the paper (section 4.2).
V_MIN_MPS = 0.0
V_MAX_MPS = 0.55
W_MAX_RADPS = 1.5

# Control period of the policy (ours: the paper does not state it; 10 Hz is the usual Gazebo step).
CONTROL_PERIOD_S = 0.1

# Camera mount: D435 on top of the Burger, looking straight ahead.
CAMERA_HEIGHT_M = 0.20
CAMERA_FORWARD_M = 0.05

# Ultrasonic ranger on the front edge of the footprint, so its range is the gap straight ahead.
ULTRASONIC_HEIGHT_M = 0.10
ULTRASONIC_FORWARD_M = FOOTPRINT_RADIUS_M


@dataclass(frozen=True)
class AccelerationLimits:
    """How fast the base can change its velocity (ours; TurtleBot3-class motors)."""

    linear_mps2: float = 1.5
    angular_radps2: float = 6.0
    brake_mps2: float = 2.0
