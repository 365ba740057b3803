"""How close each grid command would pass to what the robot remembers seeing (ours; `--command-clearance`).

The privileged teacher scores its 78 commands by rolling each one out for 1.6 s and measuring the gap it
keeps to every obstacle, the berth growing 0.15 m a second of look-ahead; near the crowd its pick is mostly
decided by which commands break the safety gap. The grid student is asked to learn that from a depth image
and its histories, and its collisions (docs/experiments.md, "A teacher with a wider safety gap") are mostly
with an obstacle just outside the view that it saw shortly before: it imitates the teacher's gap test only
roughly.

This computes the same test on the robot's own memory, with no weights: the depth-profile points of every
third of the last frames, carried into the present frame by dead reckoning
(`policy.ego_memory.remembered_points`), against each command's constant-velocity arc (the teacher's
rollout). Per command, the smallest gap over the first 0.6 s and over the whole 1.6 s, capped as the teacher
caps clearance and scaled to [-0.5, 1]. The actor reads them beside its features, command by command
(`policy.networks.Actor`), so "this command comes too close" is an input, not something to infer.

What it cannot know, the teacher can: where a walker went after it left the view. The growing berth is the
teacher's own allowance for that. All torch, batched, no scatter and no atan2, so it exports with the actor.
"""

from __future__ import annotations

import torch

from policy.ego_memory import remembered_points
from robot.platform import FOOTPRINT_RADIUS_M

HORIZON_S = 1.6
"""The teacher's rollout length (`TeacherConfig.horizon_s`)."""
STEP_S = 0.2
"""Rollout sampling: at 0.55 m/s the robot moves 0.11 m a sample, about half the safety gap."""
SHORT_HORIZON_S = 0.6
BERTH_GROWTH_MPS = 0.15
"""The teacher's berth growth per second of look-ahead (`TeacherConfig.uncertainty_mps`)."""
CAP_M = 0.6
"""Gaps above this read alike (the teacher's `clearance_cap_m`)."""
FLOOR_M = -0.3
FEATURES = 2
"""Per command: the gap over `SHORT_HORIZON_S`, then over `HORIZON_S`."""


def command_arcs(commands_raw: torch.Tensor, horizon_s: float = HORIZON_S, step_s: float = STEP_S
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """(K, 2) raw [v m/s, w rad/s] commands -> (K, T, 2) robot positions (forward, left) along each command's
    constant-velocity arc from the present pose, and the (T,) times they are reached (step_s .. horizon_s)."""
    times = torch.arange(1, round(horizon_s / step_s) + 1, dtype=torch.float32) * step_s
    v, w = commands_raw[:, 0:1].float(), commands_raw[:, 1:2].float()
    turned = w * times  # (K, T)
    straight = w.abs() < 1e-6
    safe_w = torch.where(straight, torch.ones_like(w), w)
    x = torch.where(straight, v * times, v * torch.sin(turned) / safe_w)
    y = torch.where(straight, torch.zeros_like(turned), v * (1.0 - torch.cos(turned)) / safe_w)
    return torch.stack((x, y), dim=-1), times


FRAME_STRIDE = 3
"""Every third remembered frame, counting back from the present one (ages 0, 0.3 .. 1.2 s of the 1.5 s):
consecutive frames see nearly the same points, and a third of them costs a third."""
CELL_M = 0.04
"""The gap table's resolution: a point is taken at its cell's centre, at most 2.8 cm off."""
TABLE_X_M = (-1.0, 2.0)
TABLE_Y_M = (-1.6, 1.6)
"""The area round the robot where a point can bring a command's gap under `CAP_M` (1.6 s at 0.55 m/s is
0.88 m, plus the cap and the footprint); a point outside it reads as nothing."""


def gap_table(arcs: torch.Tensor, times: torch.Tensor, short_horizon_s: float = SHORT_HORIZON_S,
              cell_m: float = CELL_M) -> torch.Tensor:
    """(cells + 1, K * FEATURES): the scaled gaps each command keeps to a lone point in each cell of the
    area round the robot (x major), the last row for a point outside it or absent (`CAP_M`, scaled: 1).

    A command's gap to a set of points is the smallest of its gaps to each, and its gap to one point is a
    fixed function of where the point is, so it is tabulated once: a batch then costs one lookup per point
    and a minimum, instead of every point against every arc sample."""
    nx, ny = table_shape(cell_m)
    xs = TABLE_X_M[0] + (torch.arange(nx, dtype=torch.float32) + 0.5) * cell_m
    ys = TABLE_Y_M[0] + (torch.arange(ny, dtype=torch.float32) + 0.5) * cell_m
    centres = torch.stack(torch.meshgrid(xs, ys, indexing="ij"), dim=-1).reshape(-1, 1, 1, 2)
    distance = (arcs[None] - centres).norm(dim=-1)  # (cells, K, T)
    gap = distance - FOOTPRINT_RADIUS_M - BERTH_GROWTH_MPS * times
    short = int((times <= short_horizon_s + 1e-6).sum())
    gaps = torch.stack((gap[..., :short].amin(dim=-1), gap.amin(dim=-1)), dim=-1)  # (cells, K, FEATURES)
    table = (gaps.clamp(FLOOR_M, CAP_M) / CAP_M).reshape(len(centres), -1)
    return torch.cat((table, torch.ones(1, table.shape[1])), dim=0)


def table_shape(cell_m: float = CELL_M) -> tuple[int, int]:
    """Cells of the gap table along x and y (plain ints, so an exported graph holds them as constants)."""
    return (round((TABLE_X_M[1] - TABLE_X_M[0]) / cell_m), round((TABLE_Y_M[1] - TABLE_Y_M[0]) / cell_m))


def command_gaps(points: torch.Tensor, present: torch.Tensor, table: torch.Tensor, cell_m: float = CELL_M
                 ) -> torch.Tensor:
    """(B, N, 2) remembered points (forward, left) with (B, N) 0/1 present, the `gap_table` -> (B, K *
    FEATURES) scaled gaps: per command, the smallest gap between the robot's footprint along its arc and any
    point, less the growing berth, over the short then the whole horizon, (clamped to [FLOOR_M, CAP_M]) /
    CAP_M."""
    nx, ny = table_shape(cell_m)
    ix = torch.floor((points[..., 0] - TABLE_X_M[0]) / cell_m)
    iy = torch.floor((points[..., 1] - TABLE_Y_M[0]) / cell_m)
    inside = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny) & (present > 0.5)
    index = torch.where(inside, ix * ny + iy, torch.full_like(ix, nx * ny)).long()
    return table[index].amin(dim=1)


def clearance_features(depth_history: torch.Tensor, action_history: torch.Tensor, valid: torch.Tensor,
                       table: torch.Tensor, steps: int, tan_bearing: torch.Tensor) -> torch.Tensor:
    """The observation's histories -> (B, K * FEATURES) per-command gaps, command-major (the actor's order)."""
    x, y, _z, seen = remembered_points(depth_history, action_history, valid, steps, tan_bearing)
    frames = torch.arange(x.shape[1] - 1, -1, -FRAME_STRIDE, device=x.device)
    batch = x.shape[0]
    points = torch.stack((x[:, frames], y[:, frames]), dim=-1).reshape(batch, -1, 2)
    return command_gaps(points, seen[:, frames].reshape(batch, -1), table)
