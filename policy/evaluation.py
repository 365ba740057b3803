"""The evaluation harness behind `sanav eval`: fixed seeds per episode index, metrics with Wilson intervals.

Episode i of a run with seed S always uses env seed S + i, whichever worker runs it, so two controllers
evaluated with the same seed meet exactly the same layouts and obstacle motions, and a result can be
reproduced from its JSON.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from policy.teacher import SEARCH_MODES
from safety.rules import Outcome
from sim.collision_geometry import collision_breakdown


class Controller(Protocol):
    name: str

    def reset(self) -> None: ...

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray: ...


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion (95% by default); (0, 1) when n == 0."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == n else min(1.0, centre + half)
    return low, high


@dataclass
class EpisodeResult:
    index: int
    seed: int
    outcome: str
    stats: dict[str, float]
    trajectory: list[tuple[float, float]] | None = None
    obstacles: list[list[tuple[float, float]]] | None = None
    target_xy: tuple[float, float] | None = None


class TeacherController:
    """The privileged teacher behind the Controller interface: it reads the env's true state, not the obs.

    For evaluation only (it shows the ceiling the depth student is distilled from); never deployable. The
    settings are `teacher_for`'s, as `sanav distill` passes them.
    """

    name = "teacher"

    def __init__(self, fov_aware: bool = False, full_for_crossing: bool = False, safety_gap_m: float | None = None,
                 memory_s: float | None = None, search: bool | str = False, search_spin_s: float | None = None,
                 belief_spread_mps: float | None = None, occlusion: bool = False, belief_coast_s: float = 0.0,
                 look_weight: float = 0.0, acceleration_limited: bool = False,
                 velocity_decay_s: float | None = None) -> None:
        self.env = None
        self.teacher = None
        self.settings = {"fov_aware": fov_aware, "full_for_crossing": full_for_crossing, "safety_gap_m": safety_gap_m,
                         "memory_s": memory_s, "search": search, "search_spin_s": search_spin_s,
                         "belief_spread_mps": belief_spread_mps, "occlusion": occlusion, "belief_coast_s": belief_coast_s,
                         "look_weight": look_weight, "acceleration_limited": acceleration_limited,
                         "velocity_decay_s": velocity_decay_s}
        """`policy.distill.teacher_for`'s keyword arguments."""
        self.name = "teacher-fov" if fov_aware else "teacher"

    def bind(self, env) -> None:
        from policy.distill import teacher_for

        if env is not self.env:
            self.env, self.teacher = env, teacher_for(env, **self.settings)

    def reset(self) -> None:
        if self.teacher is not None:
            self.teacher.reset()

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return self.teacher.act(self.env.privileged_state())


TEACHER_OPTIONS = {"gap": "safety_gap_m", "memory": "memory_s", "spin": "search_spin_s", "belief": "belief_spread_mps",
                   "coast": "belief_coast_s", "look": "look_weight", "decay": "velocity_decay_s"}


def parse_teacher_spec(spec: str) -> TeacherController:
    """'teacher' or 'teacher-fov', optionally with
    ':gap=M,memory=S,crossing=full,search[=MODE],spin=S,belief=V,coast=S,occlusion=1,look=W,accel=1,decay=S'
    (`sanav distill`'s --teacher-gap, --teacher-memory, --full-teacher-for-crossing, --teacher-search with
    --teacher-search-mode, --teacher-belief, --teacher-velocity-decay). For evaluation only: spin=S, how long
    spin_then_waypoint turns first; occlusion=1, a teacher-fov that sees only what is in the camera's line of
    sight; coast=S, a believing teacher's obstacles out of view carried on by their last-seen velocity for up
    to S seconds; look=W, a teacher-fov that glances where it has not looked lately
    (`TeacherConfig.look_weight`); accel=1, rollouts reached from the present twist at the base's acceleration
    limits (`TeacherConfig.acceleration_limited`); decay=S, Brownian obstacles planned moving on at their
    velocity fading with time constant S (`TeacherConfig.velocity_decay_s`), a teacher-fov's too."""
    kind, _, options = spec.partition(":")
    kwargs: dict[str, Any] = {"fov_aware": kind == "teacher-fov"}
    for item in filter(None, options.split(",")):
        key, _, value = item.partition("=")
        if key == "crossing" and value == "full":
            kwargs["full_for_crossing"] = True
            continue
        if key == "occlusion" and value in ("", "1"):
            kwargs["occlusion"] = True
            continue
        if key == "accel" and value in ("", "1"):
            kwargs["acceleration_limited"] = True
            continue
        if key == "search" and (not value or value in (*SEARCH_MODES, "auto")):
            kwargs["search"] = value or True
            continue
        try:
            number = float(value)
        except ValueError:
            number = float("nan")
        if key not in TEACHER_OPTIONS or not number > 0.0:
            raise ValueError(f"teacher option {item!r}: expected gap=M, memory=S (both > 0), crossing=full, "
                             f"search[={'|'.join((*SEARCH_MODES, 'auto'))}], spin=S, belief=V, coast=S, look=W, decay=S (> 0), "
                             "occlusion=1 or accel=1")
        kwargs[TEACHER_OPTIONS[key]] = number
    return TeacherController(**kwargs)


def make_controller(spec: str) -> Controller:
    """'scripted' for the baseline, 'teacher' (or 'teacher-fov', limited to what the camera saw; either with
    options, see `parse_teacher_spec`) for the privileged planner, 'teacher-memory' (`policy.memory_planner`)
    for that planner on the robot's depth memory, or a checkpoint path."""
    if spec == "scripted":
        from policy.scripted import ScriptedController

        return ScriptedController()
    if spec.partition(":")[0] in ("teacher", "teacher-fov"):
        return parse_teacher_spec(spec)
    if spec.partition(":")[0] == "teacher-memory":
        from policy.memory_planner import parse_memory_planner_spec

        return parse_memory_planner_spec(spec)
    from policy.checkpoint import load_controller

    return load_controller(spec)


def run_episode(env, controller: Controller, index: int, seed: int, record: bool = False) -> EpisodeResult:
    """One episode with env seed `seed`; records the trajectory when asked (for plots)."""
    obs, info = env.reset(seed=seed)
    if hasattr(controller, "bind"):
        controller.bind(env.unwrapped)
    controller.reset()
    trajectory = [tuple(info["robot_pose"][:2])] if record else None
    obstacles = [[tuple(p) for p in env.unwrapped.world.obstacle_xy]] if record else None
    target_xy = tuple(info["target_xy"]) if record else None
    while True:
        action = controller.act(obs)
        verdict = getattr(controller, "terminal_outcome", None)
        if verdict is not None:  # the supervisor ended the episode (sanav eval --supervisor), as in the stack
            return EpisodeResult(index, seed, verdict, env.unwrapped.episode_summary(), trajectory, obstacles, target_xy)
        obs, _reward, terminated, truncated, info = env.step(action)
        if record:
            trajectory.append(tuple(info["robot_pose"][:2]))
            obstacles.append([tuple(p) for p in env.unwrapped.world.obstacle_xy])
        if terminated or truncated:
            return EpisodeResult(index, seed, info["outcome"], info["episode_stats"], trajectory, obstacles, target_xy)


JUDGE_SEED = 20_000
"""The training loops' judge episodes are seeded 20000 + i, apart from `sanav eval --seed 0`'s."""


def judge_success(agent, scenario: str, episodes: int, env=None) -> float:
    """A training loop's judge: the success of an agent's deterministic actions on fixed episodes of `scenario`,
    the same ones every round (`env`: one of the loop's own, to save building another)."""
    from policy.checkpoint import AgentController
    from sim.env import CrowdNavEnv

    env = env or CrowdNavEnv(scenario=scenario)
    student = AgentController(agent, "student")
    outcomes = [run_episode(env, student, i, JUDGE_SEED + i).outcome for i in range(episodes)]
    return float(np.mean([o == "success" for o in outcomes]))


@dataclass(frozen=True)
class EvalJob:
    """One worker's share of an evaluation: which episodes, and how the harness is set up for them."""

    scenario: str
    controller_spec: str
    env_kwargs: dict[str, Any]
    indices: list[int]
    seed: int
    record_first: int = 0
    supervised: bool = False
    pipeline: bool = False
    proposal_latency_s: float = 0.0
    pipeline_camera: tuple[int, int] | None = None
    """(width, height) of the rendered frames with `pipeline`; None: the sim profile's."""


def _worker(job: EvalJob) -> list[EpisodeResult]:
    import torch

    torch.set_num_threads(1)
    import sim  # noqa: F401  (registers the env)
    from sim.env import CrowdNavEnv

    env_kwargs, indices, seed = job.env_kwargs, job.indices, job.seed
    if job.supervised:
        from dataclasses import replace

        from safety.rules import DEFAULT_LIMITS

        # As `sanav sim`'s world: success is the supervisor's to judge, from its sensors (collisions and the
        # timeout stay physical).
        env_kwargs = {**env_kwargs, "limits": replace(DEFAULT_LIMITS, success_gap_m=-1.0)}
    env = CrowdNavEnv(scenario=job.scenario, **env_kwargs)
    if job.pipeline:
        from policy.pipeline_eval import SIM_CAMERA, PipelineController
        from sim.d435 import D435Config

        camera = SIM_CAMERA if job.pipeline_camera is None else D435Config(*job.pipeline_camera)
        controller = PipelineController(job.controller_spec, camera=camera, seed=seed + indices[0])
    else:
        controller = make_controller(job.controller_spec)
    if job.supervised:
        from safety.sim_gate import SupervisedController

        controller = SupervisedController(controller, seed=seed + indices[0],
                                          proposal_latency_s=job.proposal_latency_s)
    out = [run_episode(env, controller, i, seed + i, record=i < job.record_first) for i in indices]
    env.close()
    return out


def evaluate(
    scenario: str,
    controller_spec: str,
    episodes: int,
    seed: int = 0,
    workers: int | None = None,
    env_kwargs: dict[str, Any] | None = None,
    record_first: int = 0,
    progress: Callable[[int], None] | None = None,
    supervised: bool = False,
    pipeline: bool = False,
    proposal_latency_s: float = 0.0,
    pipeline_camera: tuple[int, int] | None = None,
) -> list[EpisodeResult]:
    """Run `episodes` episodes split over worker processes; results come back ordered by index.

    `supervised` puts the safety supervisor between controller and env (safety.sim_gate), as in `sanav sim`;
    `pipeline` runs the policy service's detector and observation builder on rendered frames instead of the
    emulated detection (policy.pipeline_eval); `proposal_latency_s` (with `supervised`) is how long after its
    frame a proposal reaches the gate, as measured in the stack (`sanav bench stack`).
    """
    workers = max(1, min(workers or os.cpu_count() or 1, episodes))
    env_kwargs = env_kwargs or {}
    chunk = max(1, min(10, episodes // (workers * 4) or 1))
    jobs = [
        EvalJob(scenario, controller_spec, env_kwargs, list(range(i, min(i + chunk, episodes))), seed, record_first,
                supervised, pipeline, proposal_latency_s, pipeline_camera)
        for i in range(0, episodes, chunk)
    ]
    results: list[EpisodeResult] = []
    if workers == 1:
        for job in jobs:
            batch = _worker(job)
            results.extend(batch)
            if progress:
                progress(len(batch))
    else:
        with mp.get_context("spawn").Pool(workers) as pool:
            for batch in pool.imap_unordered(_worker, jobs):
                results.extend(batch)
                if progress:
                    progress(len(batch))
    return sorted(results, key=lambda r: r.index)


def _mean(values: Iterable[float]) -> float | None:
    values = [v for v in values if v is not None and math.isfinite(v)]
    return float(np.mean(values)) if values else None


def summarise(results: list[EpisodeResult], scenario: str, controller_spec: str, seed: int) -> dict[str, Any]:
    """The metrics of design.md section 6; rates sum to 1."""
    n = len(results)
    counts = {o.value: sum(r.outcome == o.value for r in results) for o in Outcome}
    collisions = counts["collision_obstacle"] + counts["collision_wall"]
    successes = [r for r in results if r.outcome == Outcome.SUCCESS.value]
    spl = [
        (r.stats["optimal_path_m"] / max(r.stats["path_length_m"], r.stats["optimal_path_m"], 1e-9))
        if r.outcome == Outcome.SUCCESS.value
        else 0.0
        for r in results
    ]

    def rate(k: int) -> float:
        return k / n if n else 0.0

    collision_reports = [{"episode": r.index, **r.stats["collision"]} for r in results
                         if r.outcome == Outcome.COLLISION_OBSTACLE.value and r.stats.get("collision")]

    return {
        "scenario": scenario,
        "policy": controller_spec,
        "seed": seed,
        "episodes": n,
        "success_rate": rate(counts["success"]),
        "success_ci95": wilson_interval(counts["success"], n),
        "collision_rate": rate(collisions),
        "collision_ci95": wilson_interval(collisions, n),
        "collision_obstacle_rate": rate(counts["collision_obstacle"]),
        "collision_wall_rate": rate(counts["collision_wall"]),
        "timeout_rate": rate(counts["timeout"]),
        "timeout_ci95": wilson_interval(counts["timeout"], n),
        "mean_time_s": _mean(r.stats["time_s"] for r in successes),
        "mean_path_length_m": _mean(r.stats["path_length_m"] for r in successes),
        "spl": float(np.mean(spl)) if spl else 0.0,
        "mean_min_clearance_m": _mean(r.stats["min_clearance_m"] for r in results),
        "target_in_view_fraction": _mean(r.stats["target_in_view_fraction"] for r in results),
        "jerk_rms_mps3": _mean(r.stats["jerk_rms_mps3"] for r in results),
        "time_within_0.45m_s": _mean(r.stats["time_within_0.45m_s"] for r in results),
        "time_within_1.2m_s": _mean(r.stats["time_within_1.2m_s"] for r in results),
        "outcomes": [r.outcome for r in results],
        "obstacle_collisions": collision_reports,
        "collision_breakdown": collision_breakdown(collision_reports),
    }


RESULT_TABLE_HEADER = ("| scenario | success [95% CI] | collision (obstacle / wall) | timeout | mean time (s) | SPL | episodes |\n"
                       "|---|---|---|---|---|---|---|")
"""Header of `sanav eval-all`'s markdown table, the README's tables."""


def result_row(summary: dict[str, Any]) -> str:
    """One scenario's row of `sanav eval-all`'s table from its summary (as `summarise` or the JSON gives it), so the
    README's tables can be checked against the JSON files they came from."""
    lo, hi = summary["success_ci95"]
    mean_time = summary["mean_time_s"]
    return (f"| {summary['scenario']} | {summary['success_rate']:.3f} [{lo:.3f}, {hi:.3f}] | "
            f"{summary['collision_rate']:.3f} ({summary['collision_obstacle_rate']:.3f} / "
            f"{summary['collision_wall_rate']:.3f}) | {summary['timeout_rate']:.3f} | "
            f"{'-' if mean_time is None else f'{mean_time:.1f}'} | {summary['spl']:.3f} | {summary['episodes']} |")


def write_json(summary: dict[str, Any], path: Path) -> None:
    """Atomic write, so a reader never sees half a result."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(summary, indent=2))
    tmp.replace(path)


def plot_trajectories(results: list[EpisodeResult], scenario_name: str, path: Path) -> None:
    """Top-down plot of the recorded episodes: robot path, obstacle tracks, target, outcome."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sim.scenarios import load_scenario

    scenario = load_scenario(scenario_name)
    recorded = [r for r in results if r.trajectory]
    if not recorded:
        return
    cols = min(4, len(recorded))
    rows = math.ceil(len(recorded) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.2 * rows * scenario.arena_y_m / scenario.arena_x_m + 0.4))
    axes = np.atleast_1d(axes).ravel()
    hx, hy = scenario.half_extent
    colours = {"success": "tab:green", "collision_obstacle": "tab:red", "collision_wall": "tab:orange", "timeout": "tab:gray"}
    for ax, r in zip(axes, recorded, strict=False):
        ax.add_patch(plt.Rectangle((-hx, -hy), 2 * hx, 2 * hy, fill=False, color="k"))
        tracks = np.array(r.obstacles)
        for k in range(tracks.shape[1] if tracks.ndim == 3 else 0):
            ax.plot(tracks[:, k, 0], tracks[:, k, 1], color="0.6", lw=0.8)
            ax.add_patch(plt.Circle(tracks[-1, k], scenario.obstacles.radius_m, color="0.3"))
        traj = np.array(r.trajectory)
        ax.plot(traj[:, 0], traj[:, 1], color=colours.get(r.outcome, "b"), lw=1.5)
        ax.plot(*traj[0], "o", color="tab:blue", ms=4)
        ax.plot(*r.target_xy, "^", color="tab:orange", ms=8)
        ax.set_title(f"#{r.index} {r.outcome} {r.stats['time_s']:.1f}s", fontsize=8)
        ax.set_xlim(-hx - 0.1, hx + 0.1)
        ax.set_ylim(-hy - 0.1, hy + 0.1)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
    for ax in axes[len(recorded) :]:
        ax.axis("off")
    fig.suptitle(f"{scenario_name}: robot paths (blue dot start, orange triangle target)", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
