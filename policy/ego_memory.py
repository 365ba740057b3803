"""An egocentric memory of what the camera saw lately, rebuilt each step from the SAN's own histories (ours).

The student sees a 69 degree view; most of its collisions are with an obstacle that has just left it. The
FOV-aware teacher remembers what it saw for 1.5 s and steers round it. This gives the student the same
memory, from nothing but what the robot has: the depth profiles of the last steps (`obs["depth_history"]`,
the horizon line of each depth frame) and its own actions (`obs["action_history"]`). Each profile sector is
a point in the robot's frame of its time; dead reckoning over the actions taken since carries it into the
present frame; the points are binned into `sectors` directions round the robot as nearness (1 - range / 3 m),
the nearest per direction. A fixed computation, no weights: the network learns what to make of the map,
not how to integrate motion, which a regression on the raw rows learned only slowly.

All torch, batched, no scatter and no atan2, so it exports to ONNX with the actor.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from policy.obstacle_tracker import track_forward
from robot.platform import CAMERA_FORWARD_M, CONTROL_PERIOD_S, AccelerationLimits
from sim.d435 import D435Config
from sim.observation import PROFILE_MAX_M

EGO_SECTORS = 36
"""10 degree directions round the robot: a 0.05 m cylinder at 0.5 m spans about 11 degrees."""
EGO_STEPS = 15
"""1.5 s of frames, as long as the FOV-aware teacher remembers an obstacle (the shipped policy's)."""


def sector_bearings(profile_bins: int, image_width: int = 80, hfov_deg: float | None = None) -> torch.Tensor:
    """Tangent of each profile sector's bearing (left positive), from its centre column in the pinhole image."""
    hfov = math.radians(hfov_deg if hfov_deg is not None else D435Config().hfov_deg)
    focal = (image_width / 2.0) / math.tan(hfov / 2.0)
    columns = image_width // profile_bins
    centre_px = torch.arange(profile_bins, dtype=torch.float32) * columns + columns / 2.0 - image_width / 2.0
    return -centre_px / focal


def frame_poses(
    action_history: torch.Tensor, valid: torch.Tensor, period_s: float = CONTROL_PERIOD_S,
    accel: AccelerationLimits | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(B, T, 2) [v, w] actions and (B, T) mask -> (B, T) heading, x, y of each frame in the first frame's
    coordinates, by dead reckoning over the actions (row k's moves the robot from frame k-1 to frame k).

    With `accel`, the base follows each command under those limits (as `sim.world` does, the same limit
    speeding up and slowing down), from rest before the episode's first row, at the first row's command
    where the window starts mid-episode, and each period moves at its mean velocity; without, it is taken to
    run at the command at once (the shipped policy's map)."""
    if accel is None:
        v = action_history[..., 0] * valid * period_s
        turn = action_history[..., 1] * valid * period_s
    else:
        v, turn = _tracked_displacements(action_history, valid, period_s, accel)
    # Pose of each frame in the first frame's coordinates: heading, then the midpoint-heading displacement.
    dtheta = turn[:, 1:]
    zero = torch.zeros_like(v[:, :1])
    theta = torch.cat((zero, torch.cumsum(dtheta, dim=1)), dim=1)
    heading_mid = theta[:, :-1] + dtheta / 2.0
    pos_x = torch.cat((zero, torch.cumsum(v[:, 1:] * torch.cos(heading_mid), dim=1)), dim=1)
    pos_y = torch.cat((zero, torch.cumsum(v[:, 1:] * torch.sin(heading_mid), dim=1)), dim=1)
    return theta, pos_x, pos_y


def _tracked_displacements(action_history: torch.Tensor, valid: torch.Tensor, period_s: float,
                           accel: AccelerationLimits) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-row distance and turn of a base that tracks the commands under `accel` (B, T each).

    One step per control period: the velocity moves towards the command by at most the limit times the
    period, and the row's displacement is the period's mean velocity (exact for a ramp that does not reach
    the command within the period, within a few mm otherwise)."""
    commands = action_history * valid[..., None]
    limit = torch.tensor([accel.linear_mps2, accel.angular_radps2], dtype=commands.dtype,
                         device=commands.device) * period_s
    velocity = commands[:, 0].clone()  # a window that starts mid-episode: taken as running at its first command
    rows = []
    for k in range(commands.shape[1]):
        # Before the episode's first row the robot stands: an invalid row resets the velocity to zero.
        previous = velocity * valid[:, k : k + 1]
        velocity = previous + torch.maximum(torch.minimum(commands[:, k] - previous, limit), -limit)
        rows.append((previous + velocity) * (0.5 * period_s))
    moved = torch.stack(rows, dim=1)
    return moved[..., 0], moved[..., 1]


def remembered_points(
    depth_history: torch.Tensor,
    action_history: torch.Tensor,
    valid: torch.Tensor,
    steps: int = EGO_STEPS,
    tan_bearing: torch.Tensor | None = None,
    period_s: float = CONTROL_PERIOD_S,
    mirrored: bool = False,
    accel: AccelerationLimits | None = None,
    carve: bool = False,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The profile sectors of the last `steps` frames as points in the present robot frame.

    Returns x, y (forward, left), the depth each was seen at (m, along the optical axis) and 0/1 seen, each
    (B, steps, bins); the last frame is the present one. With `carve`, a point a later frame saw through
    (`seen_through`) is not seen."""
    _batch, _length, bins = depth_history.shape
    if carve and mirrored:
        raise ValueError("carve needs the map the right way round: a mirrored map's points are not where seen")
    if tan_bearing is None:
        tan_bearing = sector_bearings(bins)
    tan_bearing = tan_bearing.to(depth_history.device, depth_history.dtype)
    theta, pos_x, pos_y = frame_poses(action_history, valid, period_s, accel)
    theta, pos_x, pos_y = theta[:, -steps:], pos_x[:, -steps:], pos_y[:, -steps:]
    # The frames that are remembered, and their points in the robot frame of their time.
    near = depth_history[:, -steps:]
    seen = (near > 0.0).to(near.dtype) * valid[:, -steps:, None]
    z = PROFILE_MAX_M * (1.0 - near)
    local_x = CAMERA_FORWARD_M + z
    local_y = (-z if mirrored else z) * tan_bearing  # tan_bearing is left positive, as y is
    th = theta[..., None]
    world_x = pos_x[..., None] + torch.cos(th) * local_x - torch.sin(th) * local_y
    world_y = pos_y[..., None] + torch.sin(th) * local_x + torch.cos(th) * local_y
    if carve:
        seen = seen * (1.0 - _read_past(theta, pos_x, pos_y, world_x, world_y, z, valid[:, -steps:], tan_bearing))
    # Into the present frame.
    now = theta[:, -1:, None]
    rel_x = world_x - pos_x[:, -1:, None]
    rel_y = world_y - pos_y[:, -1:, None]
    x = torch.cos(now) * rel_x + torch.sin(now) * rel_y
    y = -torch.sin(now) * rel_x + torch.cos(now) * rel_y
    return x, y, z, seen


def seen_through(
    depth_history: torch.Tensor,
    action_history: torch.Tensor,
    valid: torch.Tensor,
    steps: int = EGO_STEPS,
    period_s: float = CONTROL_PERIOD_S,
    accel: AccelerationLimits | None = None,
) -> torch.Tensor:
    """(B, steps, bins) 1 where a remembered profile point was seen through by a later frame, else 0.

    A point stands where its obstacle was when the camera saw it. When a later frame looks along the point's
    bearing and reads a range beyond it (by `CARVE_MARGIN_M`; nothing within 3 m counts as 3 m), the place
    is empty now: its obstacle moved on. Without this, a walker the camera follows leaves a trail of its past
    places in the memory, a wall where there is none. `remembered_points(carve=True)` leaves these out."""
    kept = remembered_points(depth_history, action_history, valid, steps, period_s=period_s, accel=accel,
                             carve=True)[3]
    return remembered_points(depth_history, action_history, valid, steps, period_s=period_s, accel=accel)[3] - kept


CARVE_MARGIN_M = 0.15
"""How far beyond a remembered point a later frame must read for the point to be carved."""


def _read_past(theta: torch.Tensor, pos_x: torch.Tensor, pos_y: torch.Tensor, world_x: torch.Tensor,
               world_y: torch.Tensor, z: torch.Tensor, live: torch.Tensor, tan_bearing: torch.Tensor) -> torch.Tensor:
    """(B, K, P) 1 where a later frame read past point (k, p), from the frames' poses (B, K) and their points
    in the first frame's coordinates (B, K, P), as `remembered_points` has them. Each point is put into each
    later frame's camera (the pinhole whose sector bearings `tan_bearing` are) and into the two profile
    sectors whose centres bracket its bearing: a point is known only to its sector, so both must read beyond
    it (else an obstacle's edge is taken for the background past it)."""
    bins = z.shape[-1]
    # A pinhole's sector centres are evenly spaced in tan(bearing): a bearing's place on the sector axis.
    tan_first, tan_step = tan_bearing[0], tan_bearing[1] - tan_bearing[0]
    # Every point (k, p) in every frame j's camera: (B, K, P, J).
    dx = world_x[..., None] - pos_x[:, None, None, :]
    dy = world_y[..., None] - pos_y[:, None, None, :]
    cos_j, sin_j = torch.cos(theta)[:, None, None, :], torch.sin(theta)[:, None, None, :]
    ahead = cos_j * dx + sin_j * dy - CAMERA_FORWARD_M
    left = -sin_j * dx + cos_j * dy
    place = (left / ahead.clamp_min(1e-3) - tan_first) / tan_step
    first = torch.floor(place)
    second = first + 1.0
    in_view = (ahead > 0.05) & (first >= 0) & (second < bins)
    sectors = torch.arange(bins, dtype=z.dtype, device=z.device)
    either = ((first[..., None] == sectors) | (second[..., None] == sectors)).to(z.dtype)
    # The nearer of the two ranges frame j read there (one-hot over the sectors, no gather).
    read = PROFILE_MAX_M - (either * (PROFILE_MAX_M - z[:, None, None])).amax(-1)  # (B, K, P, J)
    frame = torch.arange(z.shape[1], device=z.device)
    later = (frame[None, :] > frame[:, None]).to(z.dtype)  # [k, j]: frame j after frame k
    past = (in_view & (read > ahead + CARVE_MARGIN_M)).to(z.dtype)
    return (past * later[None, :, None, :] * live[:, None, None, :]).amax(dim=-1)


def egocentric_memory(
    depth_history: torch.Tensor,
    action_history: torch.Tensor,
    valid: torch.Tensor,
    sectors: int = EGO_SECTORS,
    steps: int = EGO_STEPS,
    tan_bearing: torch.Tensor | None = None,
    period_s: float = CONTROL_PERIOD_S,
    recency: bool = False,
    mirrored: bool = False,
    tracking: bool = False,
    carve: bool = False,
) -> torch.Tensor:
    """(B, T, P) nearness profiles, (B, T, 2) raw [v, w] actions, (B, T) 0/1 mask -> (B, sectors) nearness.

    With `recency`, (B, 2 * sectors): the nearness map, then how lately something was seen in each direction
    (1: in the present frame, 1/steps: in the oldest remembered one, 0: not at all). The nearest-point map
    alone smears a moving obstacle into a trail with no direction; the recency along the trail says which
    end it is at now, and so which way it is going.

    With `tracking`, the map is followed by a second one in which each remembered point stands where its
    obstacle should be now (`policy.obstacle_tracker`: blobs paired frame to frame give each small obstacle a
    velocity, and its points go forward by it), and the dead reckoning of both models the base's
    acceleration limits, on which that pairing depends. Both, because the forward map is right for walkers
    that keep their course and wrong for the small arenas' Brownian cylinders, whose velocity is a random
    walk that forgets itself within half a second; the network learns which to trust.

    With `carve`, points a later frame saw through (`seen_through`: their obstacle has moved on) are left
    out of both maps, so a walker the camera followed is where it was seen last, not a trail.

    `mirrored` rebuilds the map the shipped policy was trained on, which put each profile sector on the wrong
    side of the optical axis (a sign slip: image column 0 is on the left, and it was placed on the right);
    only so that policy acts as it was trained. A new map is never mirrored.

    Row k's action is the one taken just before frame k (the env's and the policy service's order), so a
    point of frame k reaches the present frame through the actions of rows k+1 .. T-1. Sector 0 looks straight
    ahead; they go round anticlockwise. 0 where nothing was seen within 3 m in the last `steps` frames
    (at most T).
    """
    batch, _length, bins = depth_history.shape
    x, y, z, seen = remembered_points(depth_history, action_history, valid, steps, tan_bearing, period_s,
                                      mirrored, AccelerationLimits() if tracking else None, carve)
    nearest, nearness, member = _sector_map(x.reshape(batch, -1), y.reshape(batch, -1), seen.reshape(batch, -1),
                                            sectors)
    if tracking:
        moved_x, moved_y, _velocity = track_forward(x, y, z, seen, period_s, sector_width_rad(bins))
        moved, _nearness, _member = _sector_map(moved_x.reshape(batch, -1), moved_y.reshape(batch, -1),
                                                seen.reshape(batch, -1), sectors)
        nearest = torch.cat((nearest, moved), dim=1)
    if not recency:
        return nearest
    remembered = seen.shape[1]
    age_score = torch.arange(1, remembered + 1, dtype=x.dtype, device=x.device) / remembered
    point_score = ((nearness > 0.0).to(x.dtype).view(batch, remembered, bins) * age_score[:, None]).reshape(batch, -1)
    return torch.cat((nearest, (member * point_score[..., None]).amax(dim=1)), dim=1)


def _sector_map(x: torch.Tensor, y: torch.Tensor, seen: torch.Tensor, sectors: int
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(B, N) points and 0/1 seen -> (B, sectors) nearest nearness, each point's nearness and its sector."""
    distance = torch.sqrt(x * x + y * y).clamp_min(1e-6)
    nearness = (1.0 - distance / PROFILE_MAX_M).clamp(0.0, 1.0) * seen
    # Each point into the sector whose direction it is closest to (largest cosine), the nearest per sector.
    angles = torch.arange(sectors, dtype=x.dtype, device=x.device) * (2.0 * math.pi / sectors)
    cosine = (x[..., None] * torch.cos(angles) + y[..., None] * torch.sin(angles)) / distance[..., None]
    member = (cosine >= cosine.amax(dim=-1, keepdim=True)).to(x.dtype)
    return (member * nearness[..., None]).amax(dim=1), nearness, member


def sector_width_rad(profile_bins: int, hfov_deg: float | None = None) -> float:
    """Angular width of one profile sector."""
    return math.radians(hfov_deg if hfov_deg is not None else D435Config().hfov_deg) / profile_bins


def surround_nearness(robot_pose: np.ndarray, obstacle_xy: np.ndarray, radius_m: float,
                      sectors: int = EGO_SECTORS) -> np.ndarray:
    """(sectors,) nearness of the obstacles round the robot, in the egocentric map's directions (sector 0
    straight ahead, anticlockwise; each obstacle in the sector nearest its bearing) and units (1 - range /
    3 m, from the robot's centre to the obstacle's surface; 0 where none is within 3 m).

    The ground truth a distilled student is asked to predict from its features (`DistillConfig.
    surround_weight`): what its map would show if it remembered every obstacle the teacher plans round,
    where each is now."""
    out = np.zeros(sectors, np.float32)
    if len(obstacle_xy) == 0:
        return out
    x, y, yaw = (float(v) for v in robot_pose)
    rel = np.asarray(obstacle_xy, float) - (x, y)
    surface = np.linalg.norm(rel, axis=1) - radius_m
    nearness = np.clip(1.0 - surface / PROFILE_MAX_M, 0.0, 1.0)
    bearing = np.arctan2(rel[:, 1], rel[:, 0]) - yaw
    sector = np.rint(np.mod(bearing, 2.0 * math.pi) / (2.0 * math.pi / sectors)).astype(int) % sectors
    np.maximum.at(out, sector, nearness.astype(np.float32))
    return out
