"""Privileged-teacher distillation (DAgger) into the depth student: the fast variant of the shipped policy.

The student is exactly the deployed network (depth CNN + SAN + TD3 actor) and sees only what the robot sees.
The teacher (`policy.teacher`) sees the true state. Each DAgger round rolls out a mixture (the teacher acts
with probability beta, else the student), labels every visited student observation with the teacher's
action, and regresses the student's actor (and through it the CNN and SAN) onto the aggregated labels.
Rolling out the student itself is what lets it learn to recover from its own mistakes.

The result is a `san-td3` policy checkpoint; `sanav train --init-from` can fine-tune it with TD3.
"""

from __future__ import annotations

import json
import math
import sys
import time
import zipfile
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F

from policy.checkpoint import atomic_savez, describe_mismatch, load_agent, save_policy
from policy.ego_memory import EGO_SECTORS, EGO_STEPS, surround_nearness
from policy.networks import ActionScaler, obs_to_tensors
from policy.replay_buffer import dequantise_depth, quantise_depth
from policy.teacher import SEARCH_MODES, PrivilegedTeacher, TeacherConfig
from sim.observation import HIST_U, HISTORY_LEN, PROFILE_BINS, TARGET_MEMORY_FEATURES, TARGET_U

DEFAULT_MIX = ("dynamic12", "dynamic8", "dynamic4", "static4", "crossing8", "crossing12", "room_static",
               "room_crossing", "room_toward")


LR_SCHEDULES = ("constant", "cosine")


def cosine_factor(update: int, updates: int, floor: float) -> float:
    """Learning-rate factor of update `update` (0-based) of `updates`: 1 at the first, `floor` at the last."""
    if updates <= 1:
        return 1.0
    return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * update / (updates - 1)))


@dataclass
class DistillConfig:
    """DAgger settings (ours)."""

    scenarios: tuple[str, ...] = DEFAULT_MIX
    seed: int = 0
    rounds: int = 12
    steps_per_round: int = 12_000
    beta_schedule: tuple[float, ...] = (1.0, 0.5, 0.3, 0.2, 0.1)
    """Teacher share per round; later rounds use the last value, then 0 after the schedule's length x 2."""
    updates_per_round: int = 1500
    batch_size: int = 256
    lr: float = 3e-4
    capacity: int = 400_000
    eval_episodes: int = 30
    eval_scenario: str = "dynamic12"
    num_threads: int = 2
    hours: float | None = None
    cnn: str = "default"
    fov_aware_teacher: bool = False
    full_teacher_for_crossing: bool = False
    """With fov_aware_teacher: scenarios whose obstacles cut across the path keep the full teacher."""
    teacher_gap_m: float | None = None
    """The teacher's safety gap (`TeacherConfig.safety_gap_m`); None: its default."""
    teacher_gap_large_m: float | None = None
    """The teacher's safety gap in arenas larger than `LARGE_ARENA_M` (the rooms); None: `teacher_gap_m`.
    A wider gap that pays among the small arenas' moving cylinders makes the teacher wait behind standing
    pedestrians in a room, and its student time out there."""
    teacher_memory_s: float | None = None
    """How long the FOV-aware teacher remembers an obstacle it saw (`TeacherConfig.memory_s`); None: its default."""
    teacher_belief_mps: float | None = None
    """The FOV-aware teacher plans obstacles out of view where they were last seen, with a berth growing at
    this rate (`TeacherConfig.belief_spread_mps`); None: at their true places."""
    teacher_velocity_decay_s: float | None = None
    """The teacher plans Brownian obstacles moving on at their velocity fading with this time constant, a
    FOV-aware teacher's too (`TeacherConfig.velocity_decay_s`); None: the planner's defaults (kept by the full
    teacher, standing for the FOV-aware one)."""
    teacher_search: bool = False
    """The teacher searches for a target the robot has not found yet (`TeacherConfig.search_until_found`)."""
    teacher_search_mode: str = "spin"
    """How it searches: `TeacherConfig.search_mode`, or "auto" (`teacher_for`)."""
    init_from: str | None = None
    """A san-td3 checkpoint to start the student from (continues an earlier distillation)."""
    depth_memory: bool = False
    """The student's SAN tokens carry each step's depth profile (`policy.san`); with `init_from` a student
    without one is grown into one that acts exactly as it did (`grow_depth_memory`)."""
    ego_sectors: int = 0
    """Directions of the egocentric memory (`policy.ego_memory`; implies the depth memory); with `init_from`
    a student without it is grown into one with it."""
    ego_steps: int = EGO_STEPS
    """Frames the egocentric memory remembers (`SanConfig.ego_steps`; at most the 20 of the history)."""
    ego_recency: bool = False
    """The egocentric memory also says how lately each direction was seen (`SanConfig.ego_recency`)."""
    ego_tracking: bool = False
    """The egocentric memory also carries tracked obstacles forward (`SanConfig.ego_tracking`)."""
    ego_carve: bool = False
    """The egocentric memory leaves out points a later frame saw through (`SanConfig.ego_carve`)."""
    target_memory: bool = False
    """The student also reads where the target was last seen (`sim.observation.TargetMemory`); with
    `init_from` a student without it is grown into one with it (implies the depth memory)."""
    near_weight: float = 1.0
    """Weight of the samples taken within `near_gap_m` of an obstacle in the behaviour-cloning loss (1: all
    alike). The student's collisions come from the few states beside an obstacle, a small share of a
    dataset that is mostly open driving; the privileged gap picks them out at label time."""
    near_gap_m: float = 0.5
    regret_weight: float = 0.0
    """Weight of the regret loss (0: off): the teacher's regret of the student's command, read off the
    teacher's candidate grid (`PrivilegedTeacher.act_with_regret`, bilinear between candidates). Regression
    alone averages two good ways round into the bad one between them; the regret says which is worse."""
    lr_schedule: str = "constant"
    """"cosine": each round's updates anneal every learning rate from its value to `lr_floor` of it (a warm
    restart per round), so each saved round sits at the bottom of a cycle, not at Adam's full step noise."""
    lr_floor: float = 0.05
    """With "cosine": the share of each learning rate left at a round's last update."""
    profile_lr_scale: float = 10.0
    """A grown student's depth-memory embedding learns this many times faster than the rest: grown at zero into
    a student already fitted without it, at the common rate its weights stayed near zero."""
    mirror_prob: float = 0.0
    """Share of each batch seen mirrored left to right (`mirror_samples`), among the samples taken after the
    target was found (0: off). The scenarios have no handedness but the search, which always turns left, so
    the mirror doubles the states the student learns from; the search's own steps are left as they are. (The
    D435 model's holes fall on one side of depth edges; in a mirrored frame they fall on the other.)"""
    grid_actions: bool = False
    """The student's actor scores the teacher's grid of candidate commands and acts with the best
    (`NetworkConfig.action_grid`), trained by cross-entropy on the teacher's pick instead of regression on
    it. Near an obstacle the teacher's labels are mostly the grid's corners (full turn, or stop), and which
    corner often depends on what the student cannot tell apart; regression lands between them."""
    grid_without_stop: bool = False
    """With `grid_actions`: the student never acts with the standing stop (`NetworkConfig.grid_without_stop`);
    it is still trained on the teacher's stops."""
    grid_soft_temperature: float = 0.0
    """With `grid_actions`, above 0: the cross-entropy target is softmax(-regret / T) over the teacher's grid
    (`PrivilegedTeacher.act_with_regret`) instead of its one pick (0). Where two commands are nearly as good,
    a one-hot target calls one of them wrong on every sample; the soft target says both are fine and the
    commands that break the safety gap are not."""
    surround_weight: float = 0.0
    """Weight of an auxiliary loss (0: off, a training aid only): a linear readout of the student's features
    predicts `policy.ego_memory.surround_nearness` of the obstacles its teacher plans round, where they are
    now (`EGO_SECTORS` directions). Most collisions are with an obstacle that has just left the 69 degree view,
    and a student with the egocentric map acts the same with the map zeroed: this asks its features to hold
    what is round the robot. The readout is not part of the saved policy."""
    command_clearance: bool = False
    """With `grid_actions`: the actor also reads each command's gap to the remembered depth points
    (`NetworkConfig.command_clearance`, `policy.command_clearance`), the teacher's own gap test on what the
    robot saw; with `init_from` a student without it is grown into one with it (`grow_command_clearance`).
    Needs the depth memory."""
    save_dataset: bool = True
    """Write the aggregated dataset to the run folder after every round (`dataset.npz`, about 4.7 KB a sample,
    up to 1.9 GB at the default capacity), so a resumed run continues with every label it had."""
    dataset_from: str | None = None
    """A `dataset.npz` of an earlier run (or its run folder): this run starts with its samples, the newest
    `capacity` of them, so a continuation grows one dataset instead of starting afresh."""

    def __post_init__(self) -> None:
        if not self.near_weight > 0.0 or not self.near_gap_m > 0.0:
            raise ValueError(f"near_weight and near_gap_m must be > 0, got {self.near_weight} and {self.near_gap_m}")
        if not self.regret_weight >= 0.0:
            raise ValueError(f"regret_weight must be >= 0, got {self.regret_weight}")
        if self.grid_without_stop and not self.grid_actions:
            raise ValueError("grid_without_stop leaves the standing stop out of a grid actor's picks: it needs "
                             "grid_actions (--grid-actions)")
        if not self.grid_soft_temperature >= 0.0:
            raise ValueError(f"grid_soft_temperature must be >= 0, got {self.grid_soft_temperature}")
        if self.grid_soft_temperature and not self.grid_actions:
            raise ValueError("grid_soft_temperature softens a grid actor's cross-entropy target: it needs "
                             "grid_actions (--grid-actions)")
        if self.command_clearance and not self.grid_actions:
            raise ValueError("command_clearance scores a grid actor's commands: it needs grid_actions (--grid-actions)")
        if self.command_clearance and not (self.depth_memory or self.ego_sectors or self.target_memory):
            raise ValueError("command_clearance reads the remembered depth profiles: it needs the depth memory "
                             "(--depth-memory or --ego-memory)")
        if not self.surround_weight >= 0.0:
            raise ValueError(f"surround_weight must be >= 0, got {self.surround_weight}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"lr_schedule {self.lr_schedule!r}: expected one of {', '.join(LR_SCHEDULES)}")
        if not 0.0 <= self.lr_floor <= 1.0:
            raise ValueError(f"lr_floor must be in [0, 1], got {self.lr_floor}")
        if self.ego_sectors < 0:
            raise ValueError(f"ego_sectors must be >= 0, got {self.ego_sectors}")
        if not 1 <= self.ego_steps <= HISTORY_LEN:
            raise ValueError(f"ego_steps must be in 1..{HISTORY_LEN} (the history's length), got {self.ego_steps}")
        shaped = self.ego_recency or self.ego_tracking or self.ego_carve or self.ego_steps != EGO_STEPS
        if shaped and not self.ego_sectors:
            raise ValueError("ego_steps, ego_recency, ego_tracking and ego_carve shape the egocentric memory: they "
                             "need ego_sectors (--ego-memory)")
        if self.teacher_search_mode not in (*SEARCH_MODES, "auto"):
            raise ValueError(f"teacher_search_mode {self.teacher_search_mode!r}: expected one of "
                             f"{', '.join((*SEARCH_MODES, 'auto'))}")
        if not 0.0 <= self.mirror_prob <= 1.0:
            raise ValueError(f"mirror_prob must be in [0, 1], got {self.mirror_prob}")
        if self.grid_actions and self.regret_weight:
            raise ValueError("regret_weight interpolates a continuous command's regret; a grid actor (grid_actions) "
                             "picks a command: use one or the other")
        for name in ("teacher_gap_m", "teacher_gap_large_m", "teacher_memory_s", "teacher_belief_mps",
                     "teacher_velocity_decay_s"):
            value = getattr(self, name)
            if value is not None and not value > 0.0:
                raise ValueError(f"{name} must be > 0, got {value}")


RESUMABLE_FIELDS = ("rounds", "hours", "num_threads")
"""Settings a resumed run may change; every other one must match the run's checkpoint."""
CHECKPOINT_FILE = "distill_checkpoint.pt"
DATASET_FILE = "dataset.npz"
DATASET_FORMAT_VERSION = 1

LARGE_ARENA_M = 6.0
"""`teacher_for(search="auto")`: in arenas larger than this the searching teacher drives on at once."""


def teacher_for(env, fov_aware: bool = False, full_for_crossing: bool = False, safety_gap_m: float | None = None,
                memory_s: float | None = None, search: bool | str = False, search_spin_s: float | None = None,
                belief_spread_mps: float | None = None, large_arena_gap_m: float | None = None,
                occlusion: bool = False, belief_coast_s: float = 0.0, look_weight: float = 0.0,
                acceleration_limited: bool = False, velocity_decay_s: float | None = None) -> PrivilegedTeacher:
    """Planner settings per scenario: fast pedestrians need a longer look-ahead.

    `fov_aware` limits the planner to obstacles the camera has seen lately (see `TeacherConfig.fov_deg`);
    `full_for_crossing` keeps full information where obstacles cut across the path (crossing motions, or
    fast walkers), whose students lost most to the limited teacher. `safety_gap_m` and `memory_s`, when
    given, replace the planner's defaults; `search` makes it search for a target the robot has not found
    yet (`TeacherConfig.search_until_found`); `belief_spread_mps` plans a limited teacher's obstacles out of
    view where they were last seen (`TeacherConfig.belief_spread_mps`); `large_arena_gap_m`, when given,
    replaces `safety_gap_m` in arenas larger than `LARGE_ARENA_M`; `occlusion` lets a limited teacher see
    only what is in the camera's line of sight (`TeacherConfig.occlusion`), and `belief_coast_s` carries a
    believed obstacle on by its last-seen velocity (`TeacherConfig.belief_coast_s`); `acceleration_limited`
    rolls the commands out from the present twist at the base's limits (`TeacherConfig.acceleration_limited`);
    `velocity_decay_s` plans Brownian obstacles moving on at their velocity fading with that time constant, a
    limited teacher's too (`TeacherConfig.velocity_decay_s`; crossing obstacles and walkers keep their course).
    """
    obstacles = env.scenario.obstacles
    large = max(env.scenario.arena_x_m, env.scenario.arena_y_m) > LARGE_ARENA_M
    if large and large_arena_gap_m is not None:
        safety_gap_m = large_arena_gap_m
    fast = obstacles.speed_max_mps > 0.5
    crossing = fast or obstacles.motion in ("crossing", "ped_crossing")
    config = TeacherConfig(horizon_s=2.5, uncertainty_mps=0.1) if fast else TeacherConfig()
    if fov_aware and not (full_for_crossing and crossing):
        # What one depth frame and the action history can explain: obstacles seen lately, where they stand
        # (not how they move, except for fast walkers, who must be led), and keeping the way it turns.
        config = replace(config, fov_deg=env.camera.hfov_deg, use_velocity=fast, turn_consistency_weight=0.2,
                         belief_spread_mps=belief_spread_mps, occlusion=occlusion, belief_coast_s=belief_coast_s,
                         look_weight=look_weight)
    if acceleration_limited:
        config = replace(config, acceleration_limited=True)
    if velocity_decay_s is not None and obstacles.motion == "brownian":  # crossing ones and walkers keep course
        config = replace(config, use_velocity=True, velocity_decay_s=velocity_decay_s)
    if safety_gap_m is not None:
        config = replace(config, safety_gap_m=safety_gap_m)
    if memory_s is not None:
        config = replace(config, memory_s=memory_s)
    if search:
        mode = "spin" if search is True else str(search)
        if mode == "auto":  # turning finds a target in a small arena; in a large room it hides behind people
            mode = "waypoint" if large else "spin_then_waypoint"
        config = replace(config, search_until_found=True, search_mode=mode, search_spin_s=search_spin_s)
    return PrivilegedTeacher(env.scenario.obstacles.radius_m, env.world.walls, config)


def grow_depth_memory(agent, ego_sectors: int = 0, target_memory: bool = False, ego_steps: int | None = None,
                      ego_recency: bool | None = None, ego_tracking: bool | None = None,
                      ego_carve: bool | None = None):
    """A copy of a san-td3 `agent` whose SAN also reads depth profiles, acting exactly as `agent` does.

    Every weight is copied; the SAN's profile embedding starts at zero, so the new inputs start with no
    effect and distillation teaches them what to mean (`profile_lr_scale` times faster than the rest). With
    `ego_sectors` the SAN also gets the egocentric memory's branch (`policy.ego_memory`), its output layer at
    zero for the same reason; with `target_memory` the target memory's branch, likewise. A student that has
    the profiles already gets only what it lacks. `ego_steps`, `ego_recency`, `ego_tracking` and `ego_carve`
    shape a new egocentric memory (None: the SAN's own settings).
    """
    from policy.checkpoint import build_agent

    state = agent.state_dict()
    config = dict(state["config"])
    network = dict(config["network"])
    network["san"] = {**network["san"], "depth_bins": PROFILE_BINS, "ego_sectors": ego_sectors,
                      "target_memory": target_memory or network["san"].get("target_memory", False)}
    for name, value in (("ego_steps", ego_steps), ("ego_recency", ego_recency), ("ego_tracking", ego_tracking),
                        ("ego_carve", ego_carve)):
        if value is not None:
            network["san"][name] = value
    config["network"] = network
    grown = build_agent("san-td3", config)
    encoder = {k: v.clone() for k, v in agent.encoder.state_dict().items()}
    for name, value in grown.encoder.state_dict().items():
        if name not in encoder:  # the new parts: keep their fresh init, except the layers that feed the rest
            encoder[name] = torch.zeros_like(value) if name in GROWN_AT_ZERO else value.clone()
    grown.encoder.load_state_dict(encoder)
    grown.encoder_target.load_state_dict(encoder)
    grown.actor.load_state_dict(agent.actor.state_dict())
    grown.actor_target.load_state_dict(agent.actor.state_dict())
    return grown


def grow_command_clearance(agent):
    """A copy of a san-td3 grid `agent` whose actor also reads each command's gaps (`NetworkConfig.
    command_clearance`), acting exactly as `agent` does: every weight copied, the new head's last layer at
    zero. Returns (grown agent, names of the actor's new parameters)."""
    from policy.checkpoint import build_agent

    state = agent.state_dict()
    config = dict(state["config"])
    config["network"] = {**config["network"], "command_clearance": True}
    grown = build_agent("san-td3", config)
    for source, target in ((agent.encoder, grown.encoder), (agent.encoder, grown.encoder_target)):
        target.load_state_dict(source.state_dict())
    new = set(grown.actor.state_dict()) - set(agent.actor.state_dict())
    for actor in (grown.actor, grown.actor_target):
        missing, unexpected = actor.load_state_dict(agent.actor.state_dict(), strict=False)
        if set(missing) != new or unexpected:
            raise ValueError(f"grow_command_clearance: the actor's weights do not carry over ({missing}, {unexpected})")
    return grown, {name for name, _ in grown.actor.named_parameters() if name in new}


GROWN_AT_ZERO = ("san.embed_profile.weight", "san.ego_out.weight", "san.memory_out.weight")
"""The grown layers whose output reaches the rest of the network: at zero the grown student acts as before."""


@dataclass
class Dataset:
    """Aggregated (student observation, teacher action) pairs; depth stored once as uint8."""

    capacity: int
    depth_hw: tuple[int, int]
    depth_max_m: float
    profiles: bool = False
    """Keep the depth histories too (a student with a depth memory): 320 bytes a sample, else not stored."""
    regret_grid: tuple[int, int] | None = None
    """Keep the teacher's regret grid of this shape (`DistillConfig.regret_weight`), as float16."""
    surround: bool = False
    """Keep the surroundings' nearness (`DistillConfig.surround_weight`): 36 bytes a sample."""
    size: int = 0
    cursor: int = 0
    arrays: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        h, w = self.depth_hw
        n = self.capacity
        self.arrays = {
            "depth": np.zeros((n, h, w), np.uint8),
            "target": np.zeros((n, 7), np.float32),
            "target_history": np.zeros((n, 20, 3), np.float32),
            "action_history": np.zeros((n, 20, 2), np.float32),
            "history_mask": np.zeros((n, 20), np.float32),
            "label": np.zeros((n, 2), np.float32),
            "weight": np.ones(n, np.float32),
            "near": np.zeros(n, bool),
            "target_memory": np.zeros((n, TARGET_MEMORY_FEATURES), np.float32),
        }
        if self.profiles:
            self.arrays["depth_history"] = np.zeros((n, 20, PROFILE_BINS), np.uint8)
        if self.regret_grid is not None:
            self.arrays["regret"] = np.zeros((n, *self.regret_grid), np.float16)
        if self.surround:
            self.arrays["surround"] = np.zeros((n, EGO_SECTORS), np.uint8)

    def add(self, obs: dict[str, np.ndarray], label: np.ndarray, weight: float = 1.0,
            regret: np.ndarray | None = None, near: bool = False, surround: np.ndarray | None = None) -> None:
        i = self.cursor
        self.arrays["weight"][i] = weight
        self.arrays["near"][i] = near
        if self.regret_grid is not None:
            self.arrays["regret"][i] = regret
        self.arrays["depth"][i] = quantise_depth(obs["depth"], self.depth_max_m)
        for key in ("target", "target_history", "action_history", "history_mask", "target_memory"):
            self.arrays[key][i] = obs[key]
        if self.profiles:
            self.arrays["depth_history"][i] = np.rint(obs["depth_history"] * 255.0)  # 1/255 of 3 m: 12 mm
        if self.surround:
            self.arrays["surround"][i] = np.rint(surround * 255.0)
        self.arrays["label"][i] = label
        self.cursor = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def save(self, path: Path, after_round: int) -> None:
        """The filled part and the ring's write position, atomically (`atomic_savez`)."""
        meta = {"version": DATASET_FORMAT_VERSION, "capacity": self.capacity, "size": self.size,
                "cursor": self.cursor, "depth_hw": list(self.depth_hw), "depth_max_m": self.depth_max_m,
                "after_round": after_round}
        arrays = {key: value[:self.size] for key, value in self.arrays.items()}
        arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
        atomic_savez(path, arrays)

    def load(self, path: Path, exact: bool) -> dict[str, Any]:
        """Fill from a file `save` wrote; returns its meta. `exact` (a resume): the same ring, slot for slot,
        so the run goes on as if never stopped. Otherwise (seeding a new run): its samples oldest first,
        keeping the newest `capacity` of them. Refuses a file whose samples this dataset cannot hold."""
        try:
            return self._load(path, exact)
        except (OSError, EOFError, KeyError, zipfile.BadZipFile, json.JSONDecodeError) as exc:
            raise ValueError(f"dataset {path}: not a dataset sanav wrote ({type(exc).__name__}: {exc})") from exc

    def _load(self, path: Path, exact: bool) -> dict[str, Any]:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(bytes(data["meta"]).decode())
            if meta.get("version") != DATASET_FORMAT_VERSION:
                raise ValueError(f"dataset {path}: format {meta.get('version')}, expected {DATASET_FORMAT_VERSION}")
            if tuple(meta["depth_hw"]) != tuple(self.depth_hw) or meta["depth_max_m"] != self.depth_max_m:
                raise ValueError(f"dataset {path}: depth {tuple(meta['depth_hw'])} to {meta['depth_max_m']} m, "
                                 f"this student's is {tuple(self.depth_hw)} to {self.depth_max_m} m")
            missing = [key for key in self.arrays if key not in data.files]
            if missing:
                why = {"depth_history": "its student had no depth memory",
                       "regret": "it was collected without --regret-weight or --grid-soft-temperature",
                       "surround": "it was collected without --surround-weight"}
                raise ValueError(f"dataset {path} lacks {', '.join(missing)} ("
                                 + "; ".join(why.get(key, "an older format") for key in missing) + ")")
            n = int(meta["size"])
            if exact:
                if meta["capacity"] != self.capacity:
                    raise ValueError(f"dataset {path}: capacity {meta['capacity']}, this run's is {self.capacity}")
                for key, array in self.arrays.items():
                    array[:n] = data[key]
                self.size, self.cursor = n, int(meta["cursor"])
                return meta
            # A full ring's oldest sample sits at its write position; a ring not yet full is in order already.
            order = (np.arange(n) + int(meta["cursor"])) % n if n == meta["capacity"] and n else np.arange(n)
            keep = order[-self.capacity:]
            for key, array in self.arrays.items():
                array[:len(keep)] = data[key][keep]
            self.size = len(keep)
            self.cursor = self.size % self.capacity
        return meta

    def sample(self, rng: np.random.Generator, batch: int) -> Batch:
        """`batch` samples drawn uniformly."""
        idx = rng.integers(0, self.size, batch)
        obs = {k: self.arrays[k][idx]
               for k in ("target", "target_history", "action_history", "history_mask", "target_memory")}
        obs["depth"] = dequantise_depth(self.arrays["depth"][idx], self.depth_max_m)
        if self.profiles:
            obs["depth_history"] = self.arrays["depth_history"][idx].astype(np.float32) / 255.0
        regret = self.arrays["regret"][idx].astype(np.float32) if self.regret_grid is not None else None
        surround = self.arrays["surround"][idx].astype(np.float32) / 255.0 if self.surround else None
        return Batch(obs, self.arrays["label"][idx], self.arrays["weight"][idx], regret, self.arrays["near"][idx],
                     surround)


class Batch(NamedTuple):
    """Student observations, teacher actions, loss weights, (when kept) the teacher's regret grids, which
    samples were taken beside an obstacle, and (when kept) the surroundings' nearness."""

    obs: dict[str, np.ndarray]
    label: np.ndarray
    weight: np.ndarray
    regret: np.ndarray | None
    near: np.ndarray
    surround: np.ndarray | None = None


def rows_to_mirror(target_memory: np.ndarray, prob: float, rng: np.random.Generator) -> np.ndarray:
    """Which rows of a batch to mirror: each with probability `prob`, but only once the target was found
    (`target_memory[:, 0]`); before that the search turns one way by design."""
    return (target_memory[:, 0] > 0.5) & (rng.random(len(target_memory)) < prob)


def mirror_samples(obs: dict[str, np.ndarray], label: np.ndarray, rows: np.ndarray,
                   regret: np.ndarray | None = None, surround: np.ndarray | None = None) -> None:
    """Mirror the batch rows `rows` left to right, in place: the world seen in a mirror, with the teacher's
    command mirrored too. Depth columns and profile sectors reverse; image u, yaw rates and the target
    memory's lateral offset change sign. The egocentric memory is rebuilt from the mirrored rows inside the
    network, so it comes out mirrored as well (`tests/test_teacher_distill.py` checks it sector by sector)."""
    if not rows.any():
        return
    obs["depth"][rows] = obs["depth"][rows][:, :, ::-1]
    obs["target"][rows, TARGET_U] *= -1.0
    obs["target_history"][rows, :, HIST_U] *= -1.0
    obs["action_history"][rows, :, 1] *= -1.0
    obs["target_memory"][rows, 2] *= -1.0  # [known, x, y, age] in the robot frame, y to the left
    if "depth_history" in obs:
        obs["depth_history"][rows] = obs["depth_history"][rows][:, :, ::-1]
    label[rows, 1] *= -1.0
    if regret is not None:  # (B, V, W) over commands from -1 to 1 in each: w reverses
        regret[rows] = regret[rows][:, :, ::-1]
    if surround is not None:  # (B, sectors) anticlockwise from straight ahead: sector k becomes -k
        surround[rows] = np.roll(surround[rows][:, ::-1], 1, axis=1)


def soft_grid_target(regret: torch.Tensor, temperature: float) -> torch.Tensor:
    """Class probabilities over a grid actor's commands from the teacher's regret grids (B, V, W): the pick
    (regret 0) most likely, a command `temperature` worse e times less, in the actor's v-major order."""
    return torch.softmax(-regret.reshape(len(regret), -1) / temperature, dim=-1)


def interpolate_regret(regret: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """The regret of normalised commands (B, 2), bilinear on (B, V, W) grids spanning [-1, 1] in v and w.

    Bilinear so that its gradient in the command is defined between the teacher's candidates.
    """
    grid = torch.tensor(regret.shape[1:], dtype=action.dtype)
    position = (action.clamp(-1.0, 1.0) + 1.0) / 2.0 * (grid - 1)
    low = position.detach().floor().clamp(torch.zeros(2), grid - 2).long()
    frac = position - low
    rows = torch.arange(len(regret))

    def at(dv: int, dw: int) -> torch.Tensor:
        return regret[rows, low[:, 0] + dv, low[:, 1] + dw]

    fv, fw = frac[:, 0], frac[:, 1]
    return ((1 - fv) * ((1 - fw) * at(0, 0) + fw * at(0, 1))
            + fv * ((1 - fw) * at(1, 0) + fw * at(1, 1)))


class Distiller:
    """DAgger loop; writes `policy.pt`, `best_policy.pt`, `distill_log.csv` and `summary.json` to the run folder,
    and after every round `distill_checkpoint.pt` (the student, its optimiser, the RNG states, the round) and
    `dataset.npz`, from which `resume=True` continues as if the run had never stopped."""

    def __init__(self, config: DistillConfig, run_dir: Path, resume: bool = False) -> None:
        from policy.trainer import TrainConfig, make_agent
        from sim.env import CrowdNavEnv

        self.config = config
        self.run_dir = Path(run_dir)
        saved = self._read_checkpoint() if resume else None
        self.run_dir.mkdir(parents=True, exist_ok=True)
        torch.set_num_threads(config.num_threads)
        self.rng = np.random.default_rng(config.seed)
        self.envs = {name: CrowdNavEnv(scenario=name) for name in config.scenarios}
        self.teachers = {name: teacher_for(env, config.fov_aware_teacher, config.full_teacher_for_crossing,
                                           config.teacher_gap_m, config.teacher_memory_s,
                                           config.teacher_search and config.teacher_search_mode,
                                           belief_spread_mps=config.teacher_belief_mps,
                                           large_arena_gap_m=config.teacher_gap_large_m,
                                           velocity_decay_s=config.teacher_velocity_decay_s)
                         for name, env in self.envs.items()}
        first = next(iter(self.envs.values()))
        grown: set[str] = set()
        if saved is not None:
            _algo, self.agent = load_agent(self.run_dir / CHECKPOINT_FILE)
            grown = set(saved["grown"])
        elif config.init_from:
            algo, self.agent = load_agent(config.init_from)
            if algo != "san-td3":
                raise ValueError(f"init_from {config.init_from}: a {algo} policy; a student starts from a san-td3 "
                                 "one (an ensemble is not trained further: distil its members)")
            if ((self.agent.actor.grid != (0, 0)) != config.grid_actions
                    or self.agent.encoder.config.grid_without_stop != config.grid_without_stop):
                raise ValueError(f"grid_actions: the student of {config.init_from} has an actor grid of "
                                 f"{self.agent.actor.grid} (grid_without_stop "
                                 f"{self.agent.encoder.config.grid_without_stop}), asked for "
                                 f"{'a grid' if config.grid_actions else 'none'} (grid_without_stop "
                                 f"{config.grid_without_stop}); "
                                 "an actor's head is not regrown")
            san_config = self.agent.encoder.san.config
            if config.ego_sectors and san_config.ego_sectors:
                for name in ("ego_steps", "ego_recency", "ego_tracking", "ego_carve"):
                    if getattr(config, name) != getattr(san_config, name):
                        raise ValueError(f"{name}: the student of {config.init_from} has {getattr(san_config, name)}, "
                                         f"asked for {getattr(config, name)}; an egocentric memory is not reshaped")
            if ((config.depth_memory and san_config.depth_bins == 0) or config.ego_sectors > san_config.ego_sectors
                    or (config.target_memory and not san_config.target_memory)):
                before = {name for name, _ in self.agent.encoder.named_parameters()}
                # Without --ego-memory, a student's own egocentric memory keeps its shape (None: unchanged).
                ego_shape = ((config.ego_steps, config.ego_recency, config.ego_tracking, config.ego_carve)
                             if config.ego_sectors else (None, None, None, None))
                self.agent = grow_depth_memory(self.agent, max(config.ego_sectors, san_config.ego_sectors),
                                               config.target_memory, *ego_shape)
                grown = {name for name, _ in self.agent.encoder.named_parameters()} - before
        else:
            train_config = TrainConfig(algo="san-td3", seed=config.seed, cnn=config.cnn,
                                       depth_memory=config.depth_memory or config.ego_sectors > 0
                                       or config.target_memory,
                                       ego_sectors=config.ego_sectors, ego_steps=config.ego_steps,
                                       ego_recency=config.ego_recency, ego_tracking=config.ego_tracking,
                                       ego_carve=config.ego_carve)
            self.agent = make_agent(train_config, first.spec_obs, action_grid=self._teacher_grid()
                                    if config.grid_actions else (0, 0), grid_without_stop=config.grid_without_stop)
            if config.target_memory:  # grown on at zero, as the staged runs grew it
                self.agent = grow_depth_memory(self.agent, config.ego_sectors, target_memory=True)
        grown_actor: set[str] = set()
        if saved is not None:
            grown_actor = {name[len("actor."):] for name in grown if name.startswith("actor.")}
        elif config.command_clearance and not self.agent.encoder.config.command_clearance:
            self.agent, new_head = grow_command_clearance(self.agent)
            if config.init_from:  # a fresh student's head learns at the common rate, with everything else
                grown_actor = new_head
                grown |= {f"actor.{name}" for name in grown_actor}
        elif self.agent.encoder.config.command_clearance and not config.command_clearance:
            raise ValueError(f"command_clearance: the student of {config.init_from} reads command clearances; "
                             "continue it with --command-clearance (an actor's head is not removed)")
        self.scaler = ActionScaler()
        # Only a grown student's profile embedding learns faster: one trained with it from the start does not
        # lag behind the rest.
        fresh = ([p for name, p in self.agent.encoder.named_parameters() if name in grown]
                 + [p for name, p in self.agent.actor.named_parameters() if name in grown_actor])
        rest = [p for p in [*self.agent.encoder.parameters(), *self.agent.actor.parameters()]
                if not any(p is q for q in fresh)]
        # The auxiliary readout (`surround_weight`): trained with the student, kept in the run's checkpoint only.
        self.surround_head = (torch.nn.Linear(self.agent.encoder.out_features, EGO_SECTORS)
                              if config.surround_weight else None)
        if self.surround_head is not None:
            rest += list(self.surround_head.parameters())
        groups = [{"params": rest}] + ([{"params": fresh, "lr": config.lr * config.profile_lr_scale}] if fresh else [])
        self.optimizer = torch.optim.Adam(groups, lr=config.lr)
        san = self.agent.encoder.san
        self.data = Dataset(config.capacity, (first.camera.height, first.camera.width), first.camera.max_z_m,
                            profiles=san is not None and san.config.depth_bins > 0,
                            regret_grid=self._teacher_grid() if self._keeps_regret else None,
                            surround=self.surround_head is not None)
        self.grown = sorted(grown)
        self.last_success = math.nan
        self.best = -1.0
        self.next_round = 0
        self.clock_s = 0.0
        """Wall-clock of the run's earlier sessions (a resumed run's log counts on from it)."""
        self.loss_split = {"near": math.nan, "far": math.nan}
        self.surround_mse = math.nan
        if saved is not None:
            self._restore(saved)
        elif config.dataset_from:
            source = Path(config.dataset_from)
            source = source / DATASET_FILE if source.is_dir() else source
            if not source.is_file():
                raise ValueError(f"dataset_from {config.dataset_from}: no {DATASET_FILE} there")
            self.data.load(source, exact=False)

    def _read_checkpoint(self) -> dict[str, Any]:
        """The run's saved distillation state, refused if the run's settings changed (bar `RESUMABLE_FIELDS`)."""
        path = self.run_dir / CHECKPOINT_FILE
        if not path.is_file():
            raise ValueError(f"resume: no {CHECKPOINT_FILE} in {self.run_dir} (a run from before resumable "
                             "distillation, or one that never finished a round)")
        try:
            saved = torch.load(path, map_location="cpu", weights_only=False)["distill"]
        except Exception as exc:  # torch raises many kinds for a file that is not a checkpoint
            raise ValueError(f"resume: {path} is not a distillation checkpoint ({type(exc).__name__}: {exc})") from exc
        mine = {k: v for k, v in asdict(self.config).items() if k not in RESUMABLE_FIELDS}
        defaults = asdict(DistillConfig())
        theirs = {k: saved["config"].get(k, defaults[k]) for k in mine}  # a field added since: its default
        diff = describe_mismatch(json.loads(json.dumps(theirs)), json.loads(json.dumps(mine)))
        if diff:
            raise ValueError(f"resume: {path} was trained with other settings: " + "; ".join(
                d.replace("checkpoint has", "the run has").replace("expected", "now") for d in diff))
        return saved

    def _restore(self, saved: dict[str, Any]) -> None:
        if self.surround_head is not None:
            self.surround_head.load_state_dict(saved["surround_head"])
        self.optimizer.load_state_dict(saved["optimizer"])
        self.rng.bit_generator.state = saved["rng"]["numpy"]
        torch.set_rng_state(saved["rng"]["torch"])
        self.best, self.next_round, self.clock_s = saved["best"], saved["next_round"], saved["wall_clock_s"]
        path = self.run_dir / DATASET_FILE
        if not path.is_file():
            print(f"resume: no {DATASET_FILE} in {self.run_dir} (saved with save_dataset off): the dataset "
                  "starts empty", file=sys.stderr)
            return
        meta = self.data.load(path, exact=True)
        if meta["after_round"] != self.next_round - 1:
            print(f"resume: {DATASET_FILE} is from round {meta['after_round']}, the checkpoint from round "
                  f"{self.next_round - 1} (stopped between the two writes): going on with the dataset as it is",
                  file=sys.stderr)

    def _save_checkpoint(self, round_index: int, wall_clock_s: float) -> None:
        """After round `round_index`: the dataset first, then the state that says which round it is. The state
        is a policy file too (`sanav eval --policy` reads it), the loop's own state beside the weights."""
        if self.config.save_dataset:
            self.data.save(self.run_dir / DATASET_FILE, round_index)
        save_policy(self.run_dir / CHECKPOINT_FILE, "san-td3", self.agent,
                    {"recipe": "dagger-distillation", "round": round_index},
                    sections={"distill": {
                        "config": asdict(self.config), "next_round": round_index + 1, "best": self.best,
                        "wall_clock_s": wall_clock_s, "grown": self.grown, "optimizer": self.optimizer.state_dict(),
                        "surround_head": None if self.surround_head is None else self.surround_head.state_dict(),
                        "rng": {"numpy": self.rng.bit_generator.state, "torch": torch.get_rng_state()}}})

    def _teacher_grid(self) -> tuple[int, int]:
        """The teachers' candidate grid (v, w samples), one for every scenario (the regret loss's and a grid
        actor's shape)."""
        shapes = {(t.config.v_samples, t.config.w_samples) for t in self.teachers.values()}
        if len(shapes) != 1:
            raise ValueError(f"the regret loss and a grid actor need one candidate grid for every scenario's "
                             f"teacher, got {shapes}")
        return shapes.pop()

    def beta(self, round_index: int) -> float:
        schedule = self.config.beta_schedule
        if round_index < len(schedule):
            return schedule[round_index]
        return schedule[-1] if round_index < 2 * len(schedule) else 0.0

    def collect(self, steps: int, beta: float) -> dict[str, int]:
        outcomes: dict[str, int] = {}
        done = 0
        while done < steps:
            name = self.config.scenarios[int(self.rng.integers(len(self.config.scenarios)))]
            env, teacher = self.envs[name], self.teachers[name]
            obs, info = env.reset(seed=int(self.rng.integers(1 << 31)))
            teacher.reset()
            use_teacher = self.rng.random() < beta  # per-episode mixture keeps each rollout coherent
            while True:
                if self._keeps_regret:
                    label, regret = teacher.act_with_regret(env.privileged_state())
                else:
                    label, regret = teacher.act(env.privileged_state()), None
                near = info["obstacle_gap_m"] < self.config.near_gap_m  # the gap the env's step measured
                surround = self._surround(env, teacher) if self.surround_head is not None else None
                self.data.add(obs, label, self.config.near_weight if near else 1.0, regret, near, surround)
                action = label if use_teacher else self.agent.act(obs)
                obs, _r, terminated, truncated, info = env.step(action)
                done += 1
                if terminated or truncated:
                    outcomes[info["outcome"]] = outcomes.get(info["outcome"], 0) + 1
                    break
        return outcomes

    @property
    def _keeps_regret(self) -> bool:
        """The teacher's regret grids are collected for the regret loss and for the soft grid target."""
        return bool(self.config.regret_weight or self.config.grid_soft_temperature)

    @staticmethod
    def _surround(env, teacher: PrivilegedTeacher) -> np.ndarray:
        """The surroundings' nearness of the obstacles the teacher just planned with, where they are now."""
        obstacles = env.world.obstacle_xy
        known = teacher.remembered_obstacles(len(obstacles))
        return surround_nearness(env.world.robot_pose, obstacles[known], teacher.obstacle_radius)

    def train(self, updates: int) -> float:
        """`updates` cloning updates; returns the mean loss and keeps the mean squared error of the samples
        beside an obstacle and of the rest in `loss_split`, so a run's log shows where the loss sits."""
        losses = []
        split = np.zeros((2, 2))  # [near, far] x [sum of squared error, count]
        surround_errors = []
        base_lrs = [group["lr"] for group in self.optimizer.param_groups]
        for k in range(updates):
            if self.config.lr_schedule == "cosine":
                factor = cosine_factor(k, updates, self.config.lr_floor)
                for group, base in zip(self.optimizer.param_groups, base_lrs, strict=True):
                    group["lr"] = base * factor
            batch = self.data.sample(self.rng, self.config.batch_size)
            if self.config.mirror_prob:
                mirror_samples(batch.obs, batch.label,
                               rows_to_mirror(batch.obs["target_memory"], self.config.mirror_prob, self.rng),
                               batch.regret, batch.surround)
            features = self.agent.encoder(obs_to_tensors(batch.obs))
            target = self.scaler.to_normalised(torch.as_tensor(batch.label))
            if self.config.grid_actions:
                logits = self.agent.actor.logits(features)
                if self.config.grid_soft_temperature:
                    soft = soft_grid_target(torch.as_tensor(batch.regret), self.config.grid_soft_temperature)
                    per_sample = F.cross_entropy(logits, soft, reduction="none")
                else:
                    per_sample = F.cross_entropy(logits, self.agent.actor.nearest_command(target), reduction="none")
                with torch.no_grad():  # the log's squared error is of the command it acts with, as for regression
                    squared = ((self.agent.actor.commands[logits.argmax(dim=-1)] - target) ** 2).mean(dim=-1).numpy()
            else:
                predicted = self.agent.actor(features)
                per_sample = ((predicted - target) ** 2).mean(dim=-1)
                squared = per_sample.detach().numpy()
            split[0] += squared[batch.near].sum(), batch.near.sum()
            split[1] += squared[~batch.near].sum(), (~batch.near).sum()
            if self.config.regret_weight:
                per_sample = per_sample + self.config.regret_weight * interpolate_regret(
                    torch.as_tensor(batch.regret), predicted)
            if self.surround_head is not None:
                surround_error = ((torch.sigmoid(self.surround_head(features)) - torch.as_tensor(batch.surround))
                                  ** 2).mean(dim=-1)
                surround_errors.append(surround_error.mean().item())
                per_sample = per_sample + self.config.surround_weight * surround_error
            weight_t = torch.as_tensor(batch.weight)
            # Mean over the batch's weight, so near_weight = 1 is plain MSE and the step size does not grow.
            loss = per_sample.mul(weight_t).sum() / weight_t.sum()
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self.optimizer.step()
            losses.append(loss.item())
        for group, base in zip(self.optimizer.param_groups, base_lrs, strict=True):
            group["lr"] = base
        self.loss_split = {name: float(total / count) if count else math.nan
                           for name, (total, count) in zip(("near", "far"), split, strict=True)}
        self.surround_mse = float(np.mean(surround_errors)) if surround_errors else math.nan
        # The TD3 targets start from the distilled networks, so a fine-tune begins consistent.
        self.agent.encoder_target.load_state_dict(self.agent.encoder.state_dict())
        self.agent.actor_target.load_state_dict(self.agent.actor.state_dict())
        return float(np.mean(losses))

    def evaluate(self) -> float:
        from policy.evaluation import judge_success

        return judge_success(self.agent, self.config.eval_scenario, self.config.eval_episodes,
                             self.envs.get(self.config.eval_scenario))

    def run(self) -> dict[str, Any]:
        """Rounds from `next_round` until `rounds` or this session's `hours`; Ctrl-C keeps the last whole round."""
        from tqdm import tqdm

        cfg = self.config
        start = time.monotonic()
        budget = cfg.hours * 3600 if cfg.hours else math.inf
        log_path = self.run_dir / "distill_log.csv"
        stopped_by = "rounds"
        bar = tqdm(total=cfg.rounds, initial=self.next_round, unit="round", file=sys.stderr, desc="distill")
        try:
            for r in range(self.next_round, cfg.rounds):
                if time.monotonic() - start > budget:
                    stopped_by = "hours"
                    break
                self._round(r, start, log_path)
                bar.update(1)
                bar.set_postfix({f"eval_{cfg.eval_scenario}": f"{self.last_success:.2f}", "dataset": self.data.size})
        except KeyboardInterrupt:
            # Ctrl-C (or the CLI's SIGTERM) mid-round: the checkpoint of the last whole round stays.
            stopped_by = "interrupted"
        bar.close()
        summary = {"best_eval_success": self.best, "wall_clock_s": self.clock_s + time.monotonic() - start,
                   "dataset": self.data.size, "rounds_done": self.next_round, "stopped_by": stopped_by}
        (self.run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
        return summary

    def _round(self, r: int, start: float, log_path: Path) -> None:
        """Collect, train, judge, log and checkpoint round `r`."""
        from policy.trainer import append_csv_row

        cfg = self.config
        beta = self.beta(r)
        t0 = time.monotonic()
        outcomes = self.collect(cfg.steps_per_round, beta)
        t1 = time.monotonic()
        loss = self.train(cfg.updates_per_round)
        t2 = time.monotonic()
        success = self.last_success = self.evaluate()
        wall_clock_s = self.clock_s + time.monotonic() - start
        row = {"round": r, "beta": beta, "dataset": self.data.size, "bc_loss": loss,
               "bc_mse_near": self.loss_split["near"], "bc_mse_far": self.loss_split["far"],
               **({"surround_mse": self.surround_mse} if self.surround_head is not None else {}),
               "rollout_outcomes": json.dumps(outcomes), f"eval_success_{cfg.eval_scenario}": success,
               "collect_s": round(t1 - t0, 1), "train_s": round(t2 - t1, 1),
               "wall_clock_s": round(wall_clock_s, 1)}
        extra = {"recipe": "dagger-distillation", "round": r, "eval_success": success,
                 "wall_clock_s": wall_clock_s, "config": asdict(cfg)}
        save_policy(self.run_dir / "policy.pt", "san-td3", self.agent, extra)
        if success >= self.best:
            self.best = success
            save_policy(self.run_dir / "best_policy.pt", "san-td3", self.agent, extra)
        # Saved first, then logged (as in the PPO fine-tune): whoever acts on a new row finds that round's
        # policy on disk, and a stop in between loses at most the row, never logs one twice.
        self._save_checkpoint(r, wall_clock_s)
        append_csv_row(log_path, row)
        print(json.dumps(row), file=sys.stderr, flush=True)
        self.next_round = r + 1
