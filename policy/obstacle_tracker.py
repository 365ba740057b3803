"""Where a remembered obstacle is now: blobs in the depth profiles, tracked frame to frame (ours).

The egocentric memory (`policy.ego_memory`) puts every point the camera saw in the last 1.5 s where it was
seen. A cylinder crossing at 0.4 m/s has moved 0.6 m since the oldest of them, and most of the student's
collisions are with one that left the view 0.1-1.7 s before it touched the robot. This estimates each
obstacle's velocity from the profiles alone and carries its remembered points forward to where it should be
now, assuming it kept that velocity.

Fixed geometry, no weights, all torch and batched (no scatter, no atan2, no data-dependent shapes), so it
exports to ONNX inside the actor like the map it feeds:

- a *blob* is a run of adjacent profile sectors whose ranges differ by less than `JUMP_M`; one narrower than
  `MAX_WIDTH_M` is an obstacle that may move, a wider one (a wall, a crowd) is taken to stand still;
- each blob of a frame is paired with the nearest blob centre `lag` frames earlier, within how far an
  obstacle can go in that time; the displacement over the lag is its velocity (none where nothing pairs);
- every point of a blob goes forward by that velocity times its frame's age.

The robot's own motion between frames comes from dead reckoning over its actions
(`policy.ego_memory.frame_poses`); with the base's acceleration limits modelled, a static cylinder pairs
with itself at a standstill to within the profile's 4.3 degree sectors.
"""

from __future__ import annotations

import torch

JUMP_M = 0.15
"""Adjacent sectors further apart in range than this belong to different blobs."""
MAX_WIDTH_M = 0.6
"""Blobs wider than this stand still: a 0.4 m pedestrian fits, a wall seen across the view does not."""
MAX_SPEED_MPS = 1.5
"""The fastest obstacle the scenarios have (the rooms' walkers go 1.0-1.4 m/s); pairing gates on it."""
PAIR_SLACK_M = 0.1
"""Added to the pairing gate for the sectors' bearing steps and depth noise."""
TRACK_LAG = 4
"""Frames between the two blobs whose displacement is a velocity: 0.4 s, long enough for the bearing steps
of the 16 sectors (about 0.07 m at 1 m) to be small against a 0.2-0.4 m/s cylinder's motion."""
BLOB_SLOTS = 8
"""Blobs tracked per frame, from sector 0 on; more than 8 distinct things in a 69 degree view are rare, and
one beyond them keeps its place (no velocity)."""
MAX_AGE_S = 1.5
"""No point goes forward by more than this many seconds of its velocity (the 1.5 s map's oldest frame): a
longer memory would carry a stale velocity further than it is worth."""


def blob_membership(range_m: torch.Tensor, seen: torch.Tensor, jump_m: float = JUMP_M,
                    slots: int = BLOB_SLOTS) -> torch.Tensor:
    """(..., bins) ranges and 0/1 seen -> (..., bins, slots) membership: [j, c] is 1 when sector j is in blob c.

    Blob c is the (c+1)-th run of seen sectors from sector 0; unused blob slots are empty."""
    previous_seen = torch.cat((torch.zeros_like(seen[..., :1]), seen[..., :-1]), dim=-1)
    previous_range = torch.cat((range_m[..., :1], range_m[..., :-1]), dim=-1)
    continues = previous_seen * seen * ((range_m - previous_range).abs() < jump_m).to(seen.dtype)
    starts = seen * (1.0 - continues)
    blob_index = torch.cumsum(starts, dim=-1) - 1.0  # -1 before the first blob
    slot_index = torch.arange(slots, dtype=range_m.dtype, device=range_m.device)
    return (blob_index[..., None] == slot_index).to(seen.dtype) * seen[..., None]


def track_forward(
    x: torch.Tensor,
    y: torch.Tensor,
    range_m: torch.Tensor,
    seen: torch.Tensor,
    period_s: float,
    sector_width_rad: float,
    lag: int = TRACK_LAG,
    max_age_s: float = MAX_AGE_S,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Points of S frames in the present robot frame -> the same points carried to where they should be now.

    `x`, `y`, `range_m`, `seen`: (B, S, bins), frame S-1 the present one, `range_m` the depth each point was
    seen at (along the optical axis: a blob's width, taken at it, is up to 18 % short at the view's edge).
    Returns the moved (x, y) and (B, S, bins, 2) the velocity each point was given (m/s, present frame).
    """
    batch, frames, bins = x.shape
    member = blob_membership(range_m, seen)  # (B, S, bins, blobs)
    count = member.sum(dim=-2)  # (B, S, blobs)
    has_blob = (count > 0.0).to(x.dtype)
    safe_count = count.clamp_min(1.0)
    centre_x = (member * x[..., None]).sum(dim=-2) / safe_count
    centre_y = (member * y[..., None]).sum(dim=-2) / safe_count
    mean_range = (member * range_m[..., None]).sum(dim=-2) / safe_count
    width = count * sector_width_rad * mean_range
    movable = has_blob * (width <= MAX_WIDTH_M).to(x.dtype)
    velocity = torch.zeros(batch, frames, bins, 2, dtype=x.dtype, device=x.device)
    if frames > lag:
        # Distances from each blob centre of frame k (rows) to each of frame k - lag (columns).
        dx = centre_x[:, lag:, :, None] - centre_x[:, :-lag, None, :]
        dy = centre_y[:, lag:, :, None] - centre_y[:, :-lag, None, :]
        distance = torch.sqrt(dx * dx + dy * dy + 1e-12)
        far = torch.full_like(distance, 1e6)
        valid = has_blob[:, lag:, :, None] * has_blob[:, :-lag, None, :]
        distance = torch.where(valid > 0.0, distance, far)
        # Frames lag..S-1 pair back with frame k - lag; the oldest `lag` frames, which have none, pair forward.
        back = _paired_velocity(distance, dx, dy, movable[:, lag:], lag * period_s, dim=-1)
        forward = min(lag, frames - lag)
        ahead = _paired_velocity(distance[:, :forward].transpose(-1, -2), dx[:, :forward].transpose(-1, -2),
                                 dy[:, :forward].transpose(-1, -2), movable[:, :forward], lag * period_s, dim=-1)
        unpaired = torch.zeros(batch, lag - forward, member.shape[-1], 2, dtype=x.dtype, device=x.device)
        blob_velocity = torch.cat((ahead, unpaired, back), dim=1)  # (B, S, blobs, 2)
        velocity = torch.einsum("bsjc,bscd->bsjd", member, blob_velocity)
    age = torch.arange(frames - 1, -1, -1, dtype=x.dtype, device=x.device) * period_s
    age = age.clamp(max=max_age_s)[None, :, None]
    return x + velocity[..., 0] * age, y + velocity[..., 1] * age, velocity


def _paired_velocity(distance: torch.Tensor, dx: torch.Tensor, dy: torch.Tensor, movable: torch.Tensor,
                     lag_s: float, dim: int) -> torch.Tensor:
    """(B, K, blobs, candidates) distances and displacements (the later blob minus the earlier) -> (B, K,
    blobs, 2) velocity of each movable row blob from its nearest candidate within the gate; zero where none is."""
    nearest = distance.amin(dim=dim, keepdim=True)
    chosen = (distance <= nearest).to(distance.dtype)
    chosen = chosen / chosen.sum(dim=dim, keepdim=True).clamp_min(1.0)
    gate = MAX_SPEED_MPS * lag_s + PAIR_SLACK_M
    paired = movable * (nearest.squeeze(dim) < gate).to(distance.dtype)
    velocity = torch.stack(((chosen * dx).sum(dim), (chosen * dy).sum(dim)), dim=-1) / lag_s
    speed = torch.sqrt((velocity * velocity).sum(-1, keepdim=True) + 1e-12)
    return velocity * (MAX_SPEED_MPS / speed).clamp(max=1.0) * paired[..., None]
