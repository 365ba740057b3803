"""`sanav train`: the SAN-TD3 training loop, readable top to bottom (CleanRL style), resumable.

Loop: act with exploration noise -> step the env -> store in the replay buffer -> `updates_per_step` agent
updates -> every `eval_every_episodes` episodes a deterministic evaluation on fixed seeds -> checkpoint.
An obstacle-count curriculum raises the number of obstacles when the recent success rate is high.
Everything needed to resume (networks, optimisers, targets, RNG states, curriculum, counters, the replay
buffer) is written atomically to the run folder; `--resume` continues where it stopped; `--hours` stops
cleanly within the budget.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import pickle
import random
import sys
import time
import tomllib
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from policy.checkpoint import atomic_torch_save, build_agent, save_policy, versions
from policy.ego_memory import EGO_STEPS
from policy.networks import NetworkConfig
from policy.replay_buffer import ReplayBuffer
from policy.san import SanConfig
from safety.rules import DEFAULT_LIMITS, EpisodeLimits
from sim.observation import PROFILE_BINS

ALGOS = ("san-td3", "td3", "dqn-san")


@dataclass
class TrainConfig:
    """Every training setting; a TOML file may set any of them (unknown keys are refused by name)."""

    scenario: str = "dynamic12"
    algo: str = "san-td3"
    seed: int = 0
    total_steps: int = 1_000_000
    hours: float | None = None
    buffer_capacity: int = 200_000
    batch_size: int = 128
    learning_starts: int = 2_000
    updates_per_step: float = 0.5
    exploration_noise: float = 0.2
    """Gaussian exploration noise in normalised action units."""
    epsilon_start: float = 1.0
    epsilon_end: float = 0.05
    epsilon_decay_steps: int = 50_000
    """DQN only: epsilon-greedy schedule."""
    n_step: int = 3
    gamma: float = 0.99
    shift_px: int = 1
    curriculum: bool = True
    curriculum_start: int = 0
    curriculum_window: int = 50
    curriculum_promote_at: float = 0.7
    curriculum_step: int = 2
    eval_every_episodes: int = 100
    eval_episodes: int = 20
    checkpoint_every_steps: int = 20_000
    save_buffer: bool = True
    num_threads: int = 2
    cnn: str = "default"
    depth_memory: bool = False
    """san-td3 / dqn-san: the SAN's tokens also carry each step's depth profile (`policy.san`, ours)."""
    ego_sectors: int = 0
    """san-td3 / dqn-san: the SAN also reads an egocentric map of the last frames (`policy.ego_memory`, ours;
    implies depth_memory). 0: off."""
    ego_steps: int = EGO_STEPS
    """Frames the egocentric memory remembers (`SanConfig.ego_steps`)."""
    ego_recency: bool = False
    """The egocentric memory also says how lately each direction was seen (`SanConfig.ego_recency`)."""
    ego_tracking: bool = False
    """The egocentric memory also carries tracked obstacles forward (`SanConfig.ego_tracking`)."""
    ego_carve: bool = False
    """The egocentric memory leaves out points a later frame saw through (`SanConfig.ego_carve`)."""
    target_memory: bool = False
    """san-td3 / dqn-san: the SAN also reads the target memory (`sim.observation.TargetMemory`, ours; implies
    depth_memory), as the shipped policy does, so a TOML can fine-tune it."""
    init_from: str | None = None
    """A san-td3/td3 policy file (e.g. a distilled student) whose encoder and actor start the training; it
    also acts from the first step (no random-action warm-up)."""
    critic_warmup_updates: int = 0
    """TD3 only: the first updates fit the fresh critics alone (encoder and actor held), so the actor of
    `init_from` is not pushed by a critic that knows nothing yet."""
    freeze_encoder: bool = False
    """TD3 only: the critic loss never trains the encoder (fine-tuning on a distilled student's features)."""
    anchor_weight: float = 0.0
    """TD3 with init_from: weight of the pull back to the starting actor in the actor loss (`TD3Agent.set_anchor`;
    0 = plain TD3)."""
    extra_scenarios: tuple[str, ...] = ()
    """Other scenarios mixed into training at their full obstacle count (the curriculum stays on `scenario`),
    so a policy trained mainly on dynamic12 also meets the rooms and the static and crossing layouts."""
    extra_fraction: float = 0.0
    """Share of episodes drawn (uniformly) from `extra_scenarios`."""
    episode_timeout_s: float | None = None
    """Shorter episodes for quick experiments; None keeps the paper's 30 s (evaluation always uses 30 s)."""

    def __post_init__(self) -> None:
        """Checked here, so a config built in code is held to what a TOML file is."""
        self.extra_scenarios = tuple(self.extra_scenarios)  # TOML gives a list
        if self.algo not in ALGOS:
            raise ValueError(f"algo {self.algo!r}: expected one of {', '.join(ALGOS)}")
        if (self.depth_memory or self.ego_sectors or self.target_memory) and self.algo == "td3":
            raise ValueError("depth_memory, ego_sectors and target_memory live in the SAN; algo 'td3' has no SAN")
        if self.algo == "dqn-san" and (self.critic_warmup_updates or self.freeze_encoder):
            raise ValueError("critic_warmup_updates and freeze_encoder are TD3 options; dqn-san has no actor")
        if self.anchor_weight and (self.algo == "dqn-san" or not self.init_from):
            raise ValueError("anchor_weight pulls a TD3 actor back to its init_from policy: it needs both")
        if self.anchor_weight < 0 or self.critic_warmup_updates < 0:
            raise ValueError("anchor_weight and critic_warmup_updates must be >= 0")
        if not 0.0 <= self.extra_fraction <= 1.0 or (self.extra_fraction > 0.0) != bool(self.extra_scenarios):
            raise ValueError("extra_fraction in [0, 1], and > 0 exactly when extra_scenarios are given")


def load_train_config(path: Path | None, **overrides: Any) -> TrainConfig:
    raw: dict[str, Any] = {}
    if path is not None:
        raw = tomllib.loads(Path(path).read_text())
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = set(raw) - names
    if unknown:
        raise ValueError(f"train config {path}: unknown key {sorted(unknown)[0]!r}; allowed: {', '.join(sorted(names))}")
    raw.update({k: v for k, v in overrides.items() if v is not None})
    return TrainConfig(**raw)


def make_agent(config: TrainConfig, spec, action_grid: tuple[int, int] = (0, 0), grid_without_stop: bool = False):
    memory = config.depth_memory or config.ego_sectors > 0 or config.target_memory
    san = SanConfig(history_len=spec.history_len, depth_bins=PROFILE_BINS if memory else 0,
                    ego_sectors=config.ego_sectors, ego_steps=config.ego_steps, ego_recency=config.ego_recency,
                    ego_tracking=config.ego_tracking, ego_carve=config.ego_carve, target_memory=config.target_memory)
    network = NetworkConfig.from_spec(spec, use_san=config.algo != "td3", cnn=config.cnn, san=san,
                                      action_grid=action_grid, grid_without_stop=grid_without_stop)
    base = {"network": dataclasses.asdict(network), "gamma": config.gamma, "n_step": config.n_step, "seed": config.seed}
    return build_agent(config.algo, base)


@dataclass
class TrainState:
    """Counters and curriculum, saved with every checkpoint."""

    env_steps: int = 0
    episodes: int = 0
    updates: int = 0
    obstacle_count: int = 0
    wall_clock_s: float = 0.0
    recent: deque = field(default_factory=lambda: deque(maxlen=100))
    best_eval_success: float = -1.0


def append_csv_row(path: Path, row: dict[str, Any]) -> None:
    """One row of a run's log, the header first in a new file: a log that a kill leaves whole up to its last row."""
    new = not path.exists()
    with path.open("a", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(row))
        if new:
            writer.writeheader()
        writer.writerow(row)


class Trainer:
    """Owns the env, agent, buffer and run folder; `run()` trains until steps or hours are spent."""

    def __init__(self, config: TrainConfig, run_dir: Path, resume: bool = False) -> None:
        from sim.env import CrowdNavEnv

        self.config = config
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        torch.set_num_threads(config.num_threads)
        limits = EpisodeLimits(timeout_s=config.episode_timeout_s) if config.episode_timeout_s else DEFAULT_LIMITS
        self.env = CrowdNavEnv(scenario=config.scenario, limits=limits)
        self.eval_env = CrowdNavEnv(scenario=config.scenario)
        self.extra_envs = [CrowdNavEnv(scenario=name, limits=limits) for name in config.extra_scenarios]
        self._episode_env = self.env
        """The env of the running episode: `env` (the curriculum's) or one of `extra_envs`."""
        self.agent = make_agent(config, self.env.spec_obs)
        if config.init_from and not resume:
            self._init_from(config.init_from)
        if config.anchor_weight:
            from policy.checkpoint import load_agent

            # The starting policy's actor, on a resume too (it is not in the checkpoint; its file is).
            self.agent.set_anchor(load_agent(config.init_from, expect_network=self.agent.encoder.config)[1].actor,
                                  config.anchor_weight)
        self.buffer = ReplayBuffer(
            config.buffer_capacity, self.env.spec_obs, n_envs=1, n_step=config.n_step, gamma=config.gamma,
            shift_px=config.shift_px, seed=config.seed,
        )
        self.state = TrainState(obstacle_count=config.curriculum_start if config.curriculum else self.env.obstacle_count)
        self.rng = np.random.default_rng(config.seed)
        if resume:
            self._load()
        else:
            random.seed(config.seed)
            torch.manual_seed(config.seed)

    def _init_from(self, path: str) -> None:
        """Start from another policy's encoder and actor (targets too); the critics start fresh."""
        from policy.checkpoint import load_agent

        algo, source = load_agent(path, expect_network=self.agent.encoder.config)
        if algo not in ("san-td3", "td3") or self.config.algo == "dqn-san":
            raise ValueError(f"--init-from {path}: a {algo} policy cannot start a {self.config.algo} training")
        for name in ("encoder", "actor"):
            getattr(self.agent, name).load_state_dict(getattr(source, name).state_dict())
            getattr(self.agent, f"{name}_target").load_state_dict(getattr(source, name).state_dict())

    def _update(self, batch: dict[str, Any]) -> None:
        cfg = self.config
        if cfg.algo == "dqn-san":
            self.agent.update(batch)
            return
        warming = self.state.updates < cfg.critic_warmup_updates
        self.agent.update(batch, train_encoder=not (warming or cfg.freeze_encoder), train_actor=not warming)

    # -- acting -------------------------------------------------------------------------------------------
    def _act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        cfg = self.config
        if self.state.env_steps < cfg.learning_starts and not cfg.init_from:
            return self._random_action()
        if cfg.algo == "dqn-san":
            frac = min(1.0, self.state.env_steps / cfg.epsilon_decay_steps)
            epsilon = cfg.epsilon_start + frac * (cfg.epsilon_end - cfg.epsilon_start)
            return self.agent.act(obs, epsilon=epsilon)
        return self.agent.act(obs, noise_std=cfg.exploration_noise)

    def _random_action(self) -> np.ndarray:
        if self.config.algo == "dqn-san":
            from policy.dqn import DISCRETE_ACTIONS

            return DISCRETE_ACTIONS[self.rng.integers(len(DISCRETE_ACTIONS))].astype(np.float32)
        low, high = self.env.action_space.low, self.env.action_space.high
        return self.rng.uniform(low, high).astype(np.float32)

    # -- the loop -----------------------------------------------------------------------------------------
    def run(self, progress: bool = True) -> dict[str, Any]:
        from tqdm import tqdm

        cfg = self.config
        start = time.monotonic()
        budget_s = cfg.hours * 3600.0 if cfg.hours else math.inf
        base_clock = self.state.wall_clock_s
        self.env.set_obstacle_count(self.state.obstacle_count)
        obs = self._next_episode()
        bar = tqdm(total=cfg.total_steps, initial=self.state.env_steps, unit="step", file=sys.stderr,
                   disable=not progress, desc=f"train {cfg.algo} {cfg.scenario}")
        try:
            stopped_by = self._loop(obs, start, base_clock, budget_s, bar, self.state.env_steps)
        except KeyboardInterrupt:
            # Ctrl-C (or the CLI's SIGTERM): save where it stands, so --resume loses nothing.
            stopped_by = "interrupted"
        bar.close()
        if self.state.episodes and stopped_by != "interrupted":
            self._evaluate()  # the last policy competes for best_policy.pt too
        self.buffer.end_episode()
        self.state.wall_clock_s = base_clock + time.monotonic() - start
        self.save(with_buffer=cfg.save_buffer)
        self.plot_curve()
        return {"stopped_by": stopped_by, "env_steps": self.state.env_steps, "episodes": self.state.episodes,
                "updates": self.state.updates, "wall_clock_s": self.state.wall_clock_s}

    def _loop(self, obs: dict[str, np.ndarray], start: float, base_clock: float, budget_s: float, bar,
              last_checkpoint: int) -> str:
        """Steps, updates, evaluations and interim checkpoints until the steps or the hours run out."""
        cfg = self.config
        episode_return = 0.0
        update_debt = 0.0
        while self.state.env_steps < cfg.total_steps:
            if time.monotonic() - start > budget_s:
                return "hours"
            action = self._act(obs)
            next_obs, reward, terminated, truncated, info = self._episode_env.step(action)
            self.buffer.add(obs, action, reward, terminated, truncated, next_obs)
            self.state.env_steps += 1
            episode_return += reward
            obs = next_obs
            if self.state.env_steps >= cfg.learning_starts:
                update_debt += cfg.updates_per_step
                while update_debt >= 1.0:
                    self._update(self.buffer.sample(cfg.batch_size, augment=cfg.shift_px > 0))
                    self.state.updates += 1
                    update_debt -= 1.0
            if terminated or truncated:
                self.state.wall_clock_s = base_clock + time.monotonic() - start  # the logs' clock is live
                self._end_episode(info, episode_return)
                episode_return = 0.0
                obs = self._next_episode()
                rate = np.mean(self.state.recent) if self.state.recent else 0.0
                bar.set_postfix(ep=self.state.episodes, succ=f"{rate:.2f}", obst=self.state.obstacle_count,
                                upd=self.state.updates)
                if self.state.episodes % cfg.eval_every_episodes == 0:
                    self._evaluate()
            if self.state.env_steps - last_checkpoint >= cfg.checkpoint_every_steps:
                self.state.wall_clock_s = base_clock + time.monotonic() - start
                # The buffer too: a run killed between checkpoints resumes with the transitions it had, not
                # with the buffer of its previous clean stop (seconds per save, every few minutes).
                self.save(with_buffer=cfg.save_buffer)
                last_checkpoint = self.state.env_steps
            bar.update(1)
        return "steps"

    def _next_episode(self) -> dict[str, np.ndarray]:
        """Reset the next episode's env: an extra scenario with probability `extra_fraction`, else the main one."""
        cfg = self.config
        self._episode_env = self.env
        if self.extra_envs and self.rng.random() < cfg.extra_fraction:
            self._episode_env = self.extra_envs[int(self.rng.integers(len(self.extra_envs)))]
        obs, _ = self._episode_env.reset(seed=int(self.rng.integers(1 << 31)))
        return obs

    def _end_episode(self, info: dict[str, Any], episode_return: float) -> None:
        cfg = self.config
        success = info.get("outcome") == "success"
        self.state.episodes += 1
        if self._episode_env is self.env:  # the curriculum's window counts the scenario it grows
            self.state.recent.append(float(success))
        row = {"episode": self.state.episodes, "env_steps": self.state.env_steps, "updates": self.state.updates,
               "return": episode_return, "outcome": info.get("outcome"), "obstacles": self.state.obstacle_count,
               "wall_clock_s": self.state.wall_clock_s}
        if cfg.extra_scenarios:  # only then: run folders without the column keep their header
            row["scenario"] = self._episode_env.scenario.name
        self._log("train", row)
        window = list(self.state.recent)[-cfg.curriculum_window :]
        if (
            cfg.curriculum
            and len(window) == cfg.curriculum_window
            and np.mean(window) >= cfg.curriculum_promote_at
            and self.state.obstacle_count < self.env.world.max_obstacles
        ):
            self.state.obstacle_count = min(self.env.world.max_obstacles, self.state.obstacle_count + cfg.curriculum_step)
            self.env.set_obstacle_count(self.state.obstacle_count)
            self.state.recent.clear()

    def _evaluate(self) -> float:
        """Deterministic episodes on fixed seeds (10_000 + i) at the scenario's full obstacle count."""
        from policy.checkpoint import AgentController
        from policy.evaluation import run_episode

        outcomes = [run_episode(self.eval_env, AgentController(self.agent), i, 10_000 + i).outcome
                    for i in range(self.config.eval_episodes)]
        success = float(np.mean([o == "success" for o in outcomes]))
        self._log("eval", {"episode": self.state.episodes, "env_steps": self.state.env_steps,
                           "updates": self.state.updates, "success_rate": success,
                           "collision_rate": float(np.mean([o.startswith("collision") for o in outcomes])),
                           "wall_clock_s": self.state.wall_clock_s})
        if success > self.state.best_eval_success:
            self.state.best_eval_success = success
            save_policy(self.run_dir / "best_policy.pt", self.config.algo, self.agent,
                        {"eval_success_rate": success, "env_steps": self.state.env_steps})
        return success

    # -- logs and plots -----------------------------------------------------------------------------------
    def _log(self, kind: str, row: dict[str, Any]) -> None:
        append_csv_row(self.run_dir / f"{kind}_log.csv", row)

    def plot_curve(self) -> Path | None:
        return plot_learning_curve(self.run_dir, self.run_dir / "learning_curve.png")

    # -- persistence --------------------------------------------------------------------------------------
    def save(self, with_buffer: bool) -> None:
        state = {
            "format": "sanav-train",
            "format_version": 1,
            "algo": self.config.algo,
            "config": self.agent.state_dict()["config"],
            "agent": self.agent.state_dict(),
            "train_config": dataclasses.asdict(self.config),
            "train_state": pickle.dumps(self.state),
            # No env states: every episode, main or extra scenario, is reset with a seed drawn from self.rng.
            "rng": {"numpy": self.rng.bit_generator.state, "torch": torch.get_rng_state(),
                    "python": random.getstate()},
            "versions": versions(),
        }
        atomic_torch_save(state, self.run_dir / "checkpoint.pt")
        save_policy(self.run_dir / "policy.pt", self.config.algo, self.agent,
                    {"env_steps": self.state.env_steps, "episodes": self.state.episodes})
        if with_buffer:
            self.buffer.save(self.run_dir / "buffer.npz")

    def _load(self) -> None:
        path = self.run_dir / "checkpoint.pt"
        if not path.is_file():
            raise FileNotFoundError(f"--resume: no checkpoint at {path}")
        data = torch.load(path, map_location="cpu", weights_only=False)
        saved = data["train_config"]
        mine = dataclasses.asdict(self.config)
        for key in ("algo", "scenario", "cnn", "n_step"):
            if saved[key] != mine[key]:
                raise ValueError(f"--resume: {key} is {saved[key]!r} in {path}, {mine[key]!r} now")
        self.agent.load_state_dict(data["agent"])
        self.state = pickle.loads(data["train_state"])
        self.rng.bit_generator.state = data["rng"]["numpy"]
        torch.set_rng_state(data["rng"]["torch"])
        random.setstate(data["rng"]["python"])
        buffer_path = self.run_dir / "buffer.npz"
        if buffer_path.is_file():
            self.buffer = ReplayBuffer.load(buffer_path)
            # An interim checkpoint is taken mid-episode; a run killed after it restarts with a fresh episode,
            # so the interrupted one ends here (its last step bootstraps like a timeout) instead of refusing.
            self.buffer.end_episode()


def plot_learning_curve(run_dir: Path, out: Path) -> Path | None:
    """Episode return and success rate against episodes (as the paper's Figure 9)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    train_log = run_dir / "train_log.csv"
    if not train_log.exists():
        return None
    with train_log.open() as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        return None
    episodes = np.array([int(r["episode"]) for r in rows])
    returns = np.array([float(r["return"]) for r in rows])
    success = np.array([r["outcome"] == "success" for r in rows], float)
    k = max(1, min(50, len(rows) // 10))
    kernel = np.ones(k) / k
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.5))
    ax1.plot(episodes, returns, color="0.8", lw=0.5)
    ax1.plot(episodes[k - 1 :], np.convolve(returns, kernel, "valid"), color="tab:blue")
    ax1.set_xlabel("episode")
    ax1.set_ylabel("episode return")
    ax2.plot(episodes[k - 1 :], np.convolve(success, kernel, "valid"), color="tab:green", label=f"train (mean of {k})")
    eval_log = run_dir / "eval_log.csv"
    if eval_log.exists():
        with eval_log.open() as fh:
            ev = list(csv.DictReader(fh))
        if ev:
            ax2.plot([int(r["episode"]) for r in ev], [float(r["success_rate"]) for r in ev], "o-", color="tab:orange",
                     label="eval (full obstacle count)")
    ax2.set_xlabel("episode")
    ax2.set_ylabel("success rate")
    ax2.set_ylim(-0.02, 1.02)
    ax2.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def _read_csv(path: Path) -> list[dict[str, str]]:
    if not path.exists():
        return []
    with path.open() as fh:
        return list(csv.DictReader(fh))


def plot_runs(runs: list[tuple[str, Path] | tuple[str, Path, float]], out: Path) -> Path:
    """The ablation figure: each run's evaluated success against wall-clock (RL runs and distillation alike),
    and the RL runs' rolling training success against environment steps. A third item per run shifts its
    clock by that many minutes (a stage that started from an earlier run's result)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # The right panel (training success against steps) only when an RL run has a training log to fill it.
    with_rl = any((Path(run_dir) / name).is_file() for _label, run_dir, *_ in runs
                  for name in ("train_log.csv", "ppo_log.csv"))
    fig, axes = plt.subplots(1, 2 if with_rl else 1, figsize=(11 if with_rl else 6, 3.8), squeeze=False)
    ax1, ax2 = axes[0, 0], (axes[0, 1] if with_rl else None)
    for label, run_dir, *shift in runs:
        run_dir = Path(run_dir)
        offset_min = float(shift[0]) if shift else 0.0
        evals = _read_csv(run_dir / "eval_log.csv")
        if evals:
            ax1.plot([offset_min + float(r["wall_clock_s"]) / 60 for r in evals], [float(r["success_rate"]) for r in evals],
                     "o-", ms=3, label=label)
        rounds = _read_csv(run_dir / "distill_log.csv")
        if rounds:
            key = next(k for k in rounds[0] if k.startswith("eval_success_"))
            ax1.plot([offset_min + float(r["wall_clock_s"]) / 60 for r in rounds], [float(r[key]) for r in rounds], "s-", ms=3,
                     label=f"{label} ({key.removeprefix('eval_success_')})")
        ppo = _read_csv(run_dir / "ppo_log.csv")
        if ppo:  # a PPO fine-tune (policy/ppo_finetune.py): its judge, and its sampled training episodes' success
            key = next(k for k in ppo[0] if k.startswith("eval_success_"))
            judged = [r for r in ppo if r[key] not in ("", "nan")]
            ax1.plot([offset_min + float(r["wall_clock_s"]) / 60 for r in judged], [float(r[key]) for r in judged],
                     "^-", ms=3, label=f"{label} ({key.removeprefix('eval_success_')})")
            if ax2 is not None and "env_steps" in ppo[0]:
                steps = np.array([int(r["env_steps"]) for r in ppo])
                wins = np.array([float(r["success"]) * int(r["episodes"]) for r in ppo])
                episodes = np.array([int(r["episodes"]) for r in ppo], float)
                k = max(1, min(20, len(ppo) // 5))
                rolling = np.convolve(wins, np.ones(k), "valid") / np.maximum(np.convolve(episodes, np.ones(k), "valid"), 1)
                ax2.plot(steps[k - 1 :], rolling, label=f"{label} (sampled, {k} iterations)")
        train = _read_csv(run_dir / "train_log.csv")
        if train and ax2 is not None:
            steps = np.array([int(r["env_steps"]) for r in train]) if "env_steps" in train[0] else np.arange(len(train))
            success = np.array([r["outcome"] == "success" for r in train], float)
            k = max(1, min(100, len(train) // 10))
            ax2.plot(steps[k - 1 :], np.convolve(success, np.ones(k) / k, "valid"), label=f"{label} (mean of {k})")
    ax1.set_xlabel("wall-clock (min, 2-core machine)")
    ax1.set_ylabel("evaluated success rate")
    ax1.set_ylim(-0.02, 1.02)
    ax1.legend(fontsize=7)
    if ax2 is not None:
        ax2.set_xlabel("environment steps")
        ax2.set_ylabel("training success (rolling)")
        ax2.set_ylim(-0.02, 1.02)
        if ax2.lines:
            ax2.legend(fontsize=7)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
