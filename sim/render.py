"""Pictures of a scenario: top-down map, the camera's RGB and its depth (full and training resolution)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from robot.platform import FOOTPRINT_RADIUS_M
from sim.d435 import D435Config, apply_depth_model
from sim.detection_emulation import project_target_box
from sim.layout import TARGET_BASE_RADIUS_M


def draw_top_down(ax, env, trajectory: np.ndarray | None = None) -> None:
    """Arena, walls, obstacles with velocity arrows, target, robot footprint and the camera's FOV wedge."""
    import matplotlib.pyplot as plt

    scenario = env.scenario
    state = env.privileged_state()
    hx, hy = scenario.half_extent
    for x0, y0, x1, y1, _h in env.world.walls:
        ax.add_patch(plt.Rectangle((x0, y0), x1 - x0, y1 - y0, color="0.55"))
    colour = "tab:purple" if scenario.pedestrian else "0.25"
    for (x, y), (vx, vy) in zip(state["obstacle_xy"], state["obstacle_vel"], strict=False):
        ax.add_patch(plt.Circle((x, y), scenario.obstacles.radius_m, color=colour))
        if vx or vy:
            ax.arrow(x, y, vx * 0.8, vy * 0.8, width=0.01, head_width=0.06, color="tab:red", length_includes_head=True)
    tx, ty = state["target_xy"]
    ax.add_patch(plt.Circle((tx, ty), TARGET_BASE_RADIUS_M, color="tab:orange"))
    x, y, yaw = state["robot_pose"]
    hfov = math.radians(env.camera.hfov_deg)
    reach = min(env.camera.max_z_m, 2.0 * max(hx, hy))
    wedge = np.array(
        [[x, y]] + [[x + reach * math.cos(yaw + a), y + reach * math.sin(yaw + a)] for a in np.linspace(-hfov / 2, hfov / 2, 20)]
    )
    ax.fill(wedge[:, 0], wedge[:, 1], color="tab:blue", alpha=0.08)
    ax.add_patch(plt.Circle((x, y), FOOTPRINT_RADIUS_M, fill=False, color="tab:blue", lw=1.5))
    ax.plot([x, x + 0.2 * math.cos(yaw)], [y, y + 0.2 * math.sin(yaw)], color="tab:blue", lw=1.5)
    if trajectory is not None and len(trajectory) > 1:
        ax.plot(trajectory[:, 0], trajectory[:, 1], color="tab:blue", lw=1)
    ax.set_xlim(-hx - 0.2, hx + 0.2)
    ax.set_ylim(-hy - 0.2, hy + 0.2)
    ax.set_aspect("equal")


def render_scenario_png(name: str, path: Path, seed: int = 0, steps: int = 5) -> Path:
    """Reset the scenario with `seed`, drive a few scripted steps so things move, and save the three views."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from policy.scripted import ScriptedController
    from sim.env import CrowdNavEnv

    env = CrowdNavEnv(scenario=name)
    obs, _ = env.reset(seed=seed)
    controller = ScriptedController()
    for _ in range(steps):
        obs, _r, terminated, truncated, _ = env.step(controller.act(obs))
        if terminated or truncated:
            obs, _ = env.reset(seed=seed + 1)
    rgb_cam = D435Config(width=640, height=480)
    rgb = env.world.render_rgb(640, 480)
    full = D435Config(width=424, height=240)
    clean, _label = env.world.raycast_depth(full)
    depth_full = apply_depth_model(clean, full, np.random.default_rng(seed))
    cam_xyz, cam_yaw = env.world.camera_pose()
    fig, axes = plt.subplots(1, 4, figsize=(17, 3.9), gridspec_kw={"width_ratios": [1, 1.33, 1.77, 1.67]})
    draw_top_down(axes[0], env)
    axes[0].set_title(f"{name}: top-down (seed {seed})", fontsize=9)
    axes[1].imshow(rgb)
    box = project_target_box(env.world.target_xy, cam_xyz, cam_yaw, rgb_cam)
    if box is not None:
        x0, y0, x1, y1 = box
        axes[1].add_patch(plt.Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, color="lime", lw=1.5))
    axes[1].set_title("RGB 640x480 (HFOV 69.4 deg), target box", fontsize=9)
    shown = np.where(depth_full > 0, depth_full, np.nan)
    im = axes[2].imshow(shown, cmap="turbo", vmin=0, vmax=env.camera.max_z_m)
    axes[2].set_title("depth 424x240, D435 model (white = no data)", fontsize=9)
    axes[3].imshow(np.where(obs["depth"] > 0, obs["depth"], np.nan), cmap="turbo", vmin=0, vmax=env.camera.max_z_m)
    axes[3].set_title("policy input: depth 48x80", fontsize=9)
    fig.colorbar(im, ax=axes[2:], fraction=0.025, label="z-depth (m)")
    for ax in axes[1:]:
        ax.set_xticks([])
        ax.set_yticks([])
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80, bbox_inches="tight")
    plt.close(fig)
    env.close()
    return path
