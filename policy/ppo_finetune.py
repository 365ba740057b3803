"""PPO fine-tuning of a distilled grid student on the task's own reward (ours; `sanav finetune`).

Distillation copies a teacher that sees the true state; where the student cannot tell two states apart it
learns what the teacher does on average over them, and its 78-command pick then runs a risk the teacher
never ran (the README's gap: dynamic8 0.85 against the teacher's 0.95). Reinforcement learning on the
student's own observations optimises what the student can achieve with what it sees, so it can learn, for
example, to slow where the crowd may come from beside the view. A grid student's scores are a categorical
policy, so PPO fits it with no new head: the student acts by sampling softmax(scores / temperature) while it
learns and, deployed, with the best-scored command as before (the network and its export are unchanged).

Training aids, none of them deployed: an asymmetric critic (the student's features, detached, beside the
true state: target and the nearest obstacles with their velocities, in the robot frame), a KL pull towards
the distilled student it starts from, a few critic-only iterations first so the first policy steps are taken
on a fitted value, and several scenarios stepped side by side so one batched forward serves them all.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import sys
import time
from collections import Counter
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from policy.checkpoint import describe_mismatch, load_agent, save_policy
from policy.danger import DangerGauge
from policy.networks import obs_to_tensors
from sim.reward import RewardConfig

CHECKPOINT_FILE = "ppo_checkpoint.pt"
NEAREST_OBSTACLES = 12
"""Obstacles the critic is told about, nearest first (the densest scenario has 12)."""
CRITIC_STATE = 8 + 5 * NEAREST_OBSTACLES
DEFAULT_SLOTS = ("dynamic12", "dynamic12", "dynamic12", "dynamic8", "dynamic8", "dynamic8", "dynamic4", "dynamic4",
                 "static4", "room_static", "crossing8", "room_crossing")
"""One env per entry, stepped side by side: the weight each scenario gets (the dynamic arenas, where the
targets are short, most; one of each other kind so what the student already does there is kept)."""
RESUMABLE_FIELDS = ("iterations", "hours", "num_threads", "eval_every", "workers")
REWARDS = ("paper", "progress")
"""`paper`: the env's reward as TD3 trains on it (sim/reward.py). `progress`: only its step penalty, progress
towards the target and the terminal rewards: the paper's view and risk terms pay for keeping the target in
view and for not seeing obstacles close, which a limited-FOV robot pays for with what it does not see."""


@dataclass(frozen=True)
class PpoConfig:
    """PPO constants: CleanRL's defaults where they carry over, smaller steps where a fine-tune needs them."""

    init_from: str = "policy/shipped/san_td3.pt"
    slots: tuple[str, ...] = DEFAULT_SLOTS
    seed: int = 0
    iterations: int = 200
    hours: float | None = None
    rollout_steps: int = 256
    """Steps per env per iteration (x len(slots) samples)."""
    epochs: int = 4
    minibatch: int = 512
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.1
    lr: float = 1e-5
    """Of the student (encoder and actor): small, the distilled student is already good."""
    critic_lr: float = 3e-4
    temperature: float = 0.5
    """The acting distribution is softmax(scores / temperature); 0.5 keeps the distilled student's success
    (dynamic8 0.90 sampled against 0.87 by its best command on 100 episodes), 1.0 loses a tenth of it."""
    kl_weight: float = 0.05
    """Weight of KL(distilled student || student) per sample (0: no pull)."""
    entropy_weight: float = 0.0
    critic_warmup_iterations: int = 5
    reward: str = "paper"
    collision_reward: float | None = None
    """Terminal reward of a collision in place of sim/reward.py's (None: keep it). Lower weighs a crash
    heavier against the seconds of a detour: the students crash where their teacher does not, and all but
    never time out, so the trade the step penalty sets is one a fine-tune may move."""
    danger_weight: float = 0.0
    """Penalty per step at full danger (`policy.danger`: by the true state, every command the base can reach
    comes within the collision gap in the next second), in sim/reward.py's units; 0: off. A privileged shaping term for the near misses, which
    come earlier and several times as often as the crashes."""
    reward_scale: float = 0.1
    max_grad_norm: float = 0.5
    num_threads: int = 2
    workers: int = 1
    """Processes that step the env slots (slot i in worker i mod workers); 1: in this process."""
    eval_every: int = 10
    eval_episodes: int = 50
    eval_scenario: str = "dynamic8"

    def __post_init__(self) -> None:
        if not self.slots:
            raise ValueError("slots: at least one scenario to train on")
        if self.reward not in REWARDS:
            raise ValueError(f"reward {self.reward!r}: one of {', '.join(REWARDS)}")
        if self.collision_reward is not None and not self.collision_reward < 0:
            raise ValueError(f"collision_reward {self.collision_reward}: must be below 0")
        if not 1 <= self.workers <= len(self.slots):
            raise ValueError(f"workers {self.workers}: 1 to the {len(self.slots)} slots")
        if self.danger_weight < 0:
            raise ValueError(f"danger_weight {self.danger_weight}: 0 (off) or above")
        if self.temperature <= 0:
            raise ValueError(f"temperature {self.temperature}: must be above 0")
        for name in ("rollout_steps", "epochs", "minibatch", "iterations"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} {getattr(self, name)}: at least 1")
        if not 0 < self.clip < 1 or not 0 < self.gamma <= 1 or not 0 <= self.gae_lambda <= 1:
            raise ValueError(f"clip {self.clip}, gamma {self.gamma}, gae_lambda {self.gae_lambda}: out of range")


def critic_state(env, elapsed_s: float) -> np.ndarray:
    """The true state the asymmetric critic reads, in the robot frame (never given to the student)."""
    state = env.privileged_state()
    x, y, yaw = state["robot_pose"]
    c, s = math.cos(yaw), math.sin(yaw)
    rotation = np.array([[c, s], [-s, c]])  # world -> robot
    target = rotation @ (state["target_xy"] - (x, y))
    out = np.zeros(CRITIC_STATE, np.float32)
    distance = float(np.hypot(*target))
    twist = state["robot_twist"]  # (v, lateral v, w)
    out[:8] = (target[0] / 5, target[1] / 5, distance / 5, twist[0], twist[2], elapsed_s / 30,
               float(state["target_found"]), 1.0)
    obstacles = state["obstacle_xy"]
    if len(obstacles):
        relative = (obstacles - (x, y)) @ rotation.T
        velocity = state["obstacle_vel"] @ rotation.T if len(state["obstacle_vel"]) else np.zeros_like(relative)
        order = np.argsort(np.hypot(relative[:, 0], relative[:, 1]))[:NEAREST_OBSTACLES]
        rows = np.concatenate((relative[order] / 3, velocity[order], np.ones((len(order), 1))), axis=1)
        out[8:8 + rows.size] = rows.ravel()
    return out


class Critic(nn.Module):
    """Value of a state from the student's (detached) features and the true state: an asymmetric critic."""

    def __init__(self, features: int, hidden: int = 256):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(features + CRITIC_STATE, hidden), nn.Tanh(), nn.Linear(hidden, hidden),
                                 nn.Tanh(), nn.Linear(hidden, 1))

    def forward(self, features: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat((features, state), dim=-1)).squeeze(-1)


def gae(rewards: np.ndarray, values: np.ndarray, dones: np.ndarray, last_value: np.ndarray,
        gamma: float, lam: float) -> np.ndarray:
    """Generalised advantage estimates, (T, N); `dones[t]` ends the episode after step t."""
    advantages = np.zeros_like(rewards)
    running = np.zeros(rewards.shape[1], np.float32)
    for t in reversed(range(len(rewards))):
        next_value = last_value if t == len(rewards) - 1 else values[t + 1]
        alive = 1.0 - dones[t]
        delta = rewards[t] + gamma * next_value * alive - values[t]
        running = delta + gamma * lam * alive * running
        advantages[t] = running
    return advantages


def _stack(observations: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {key: np.stack([o[key] for o in observations]) for key in observations[0]}


def reward_config(config: PpoConfig) -> RewardConfig:
    """The env reward the run trains on: its --reward terms, with --collision-reward where given."""
    base = RewardConfig()
    if config.reward == "progress":
        base = replace(base, view_visible=0.0, view_lost=0.0, centre_gain=0.0, obstacle_gain=0.0, risk_gain=0.0)
    if config.collision_reward is not None:
        base = replace(base, collision=config.collision_reward)
    return base


def log_probs(encoder, actor, obs: dict[str, torch.Tensor], temperature: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(features, log-probabilities of the grid's commands) of the acting distribution; the masked stop has
    probability zero."""
    features = encoder(obs)
    return features, F.log_softmax((actor.logits(features) + actor.pick_bias) / temperature, dim=-1)


def kl_from_anchor(anchor_logp: torch.Tensor, logp: torch.Tensor) -> torch.Tensor:
    """KL(anchor || student) per sample over the commands the anchor may pick (the masked stop, at
    log-probability about -2e9 in both, is left out rather than risk inf - inf)."""
    possible = torch.isfinite(anchor_logp) & (anchor_logp > -1e6)
    return torch.where(possible, anchor_logp.exp() * (anchor_logp - logp), 0.0).sum(-1)


class RolloutWorker:
    """Some of the run's env slots with copies of the student, its anchor and the critic; steps them in one
    batched forward per step. The episodes in flight carry over from one iteration to the next; the seeds
    of new ones and the sampling come from (seed, worker, iteration), so a resumed run needs no RNG state."""

    def __init__(self, config: PpoConfig, slots: list[str], worker: int) -> None:
        from sim.env import CrowdNavEnv

        self.config, self.worker = config, worker
        _algo, self.agent = load_agent(config.init_from)
        _algo, anchor = load_agent(config.init_from)
        self.anchor_encoder, self.anchor_actor = anchor.encoder.eval(), anchor.actor.eval()
        self.critic = Critic(self.agent.encoder.out_features)
        self.commands = self.agent.scaler.to_raw(self.agent.actor.commands).numpy()
        self.envs = [CrowdNavEnv(scenario=name, reward=reward_config(config)) for name in slots]
        self.gauges: list[DangerGauge | None] = [None] * len(self.envs)
        """Each env's danger gauge for its present episode (its walls), made at the episode's reset."""
        self.obs: list[dict[str, np.ndarray]] | None = None
        self.elapsed = np.zeros(len(self.envs))

    def collect(self, weights: dict[str, Any], iteration: int) -> dict[str, Any]:
        """One iteration's rollout with the given student and critic weights: (T, n) arrays, the stacked
        observations, the last states' values and the finished episodes' outcomes."""
        self.agent.encoder.load_state_dict(weights["encoder"])
        self.agent.actor.load_state_dict(weights["actor"])
        self.critic.load_state_dict(weights["critic"])
        cfg = self.config
        rng = np.random.default_rng((cfg.seed, self.worker, iteration))
        sampler = torch.Generator().manual_seed(int(rng.integers(1 << 62)))
        if self.obs is None:  # a fresh run, or a resumed one: new episodes
            self.obs = [env.reset(seed=int(rng.integers(1 << 31)))[0] for env in self.envs]
            self.gauges = [self._gauge(env) for env in self.envs]
        steps, n, grid = cfg.rollout_steps, len(self.envs), len(self.commands)
        out: dict[str, Any] = {"obs": [], "state": np.zeros((steps, n, CRITIC_STATE), np.float32),
                               "action": np.zeros((steps, n), np.int64), "logp": np.zeros((steps, n), np.float32),
                               "anchor_logp": np.zeros((steps, n, grid), np.float32),
                               "value": np.zeros((steps, n), np.float32), "reward": np.zeros((steps, n), np.float32),
                               "done": np.zeros((steps, n), np.float32),
                               "danger": np.zeros((steps, n), np.float32), "outcomes": []}
        for t in range(steps):
            batch = _stack(self.obs)
            state = np.stack([critic_state(env, e) for env, e in zip(self.envs, self.elapsed, strict=True)])
            tensors = obs_to_tensors(batch)
            with torch.inference_mode():
                features, logp = log_probs(self.agent.encoder, self.agent.actor, tensors, cfg.temperature)
                _f, anchor_logp = log_probs(self.anchor_encoder, self.anchor_actor, tensors, cfg.temperature)
                value = self.critic(features, torch.as_tensor(state))
                action = torch.multinomial(logp.exp(), 1, generator=sampler).squeeze(-1)
            out["obs"].append(batch)
            out["state"][t], out["value"][t], out["action"][t] = state, value.numpy(), action.numpy()
            out["logp"][t] = logp.gather(-1, action[:, None]).squeeze(-1).numpy()
            out["anchor_logp"][t] = anchor_logp.numpy()
            for i, env in enumerate(self.envs):
                obs, reward, terminated, truncated, info = env.step(self.commands[int(action[i])])
                self.elapsed[i] = info["elapsed_s"]
                if cfg.danger_weight:
                    out["danger"][t, i] = self.gauges[i].danger(env.privileged_state())
                    reward -= cfg.danger_weight * out["danger"][t, i]
                out["reward"][t, i] = reward * cfg.reward_scale
                # The 30 s timeout ends an episode as the task does (with its own reward), not bootstrapped
                # through: the critic reads the time elapsed, so it knows how near the end a state is.
                if terminated or truncated:
                    out["done"][t, i] = 1.0
                    out["outcomes"].append((env.scenario.name, info["outcome"]))
                    obs, _info = env.reset(seed=int(rng.integers(1 << 31)))
                    self.gauges[i] = self._gauge(env)
                    self.elapsed[i] = 0.0
                self.obs[i] = obs
        state = np.stack([critic_state(env, e) for env, e in zip(self.envs, self.elapsed, strict=True)])
        with torch.inference_mode():
            features = self.agent.encoder(obs_to_tensors(_stack(self.obs)))
            out["last_value"] = self.critic(features, torch.as_tensor(state)).numpy()
        out["obs"] = _stack(out["obs"])  # (T, n, ...)
        return out

    def _gauge(self, env) -> DangerGauge | None:
        if not self.config.danger_weight:
            return None
        return DangerGauge(env.scenario.obstacles.radius_m, env.world.walls)


def _worker_loop(config: PpoConfig, slots: list[str], worker: int, conn) -> None:
    """A spawned process's side of `RolloutWorker`: collect on request until told to stop."""
    torch.set_num_threads(1)
    rollout = RolloutWorker(config, slots, worker)
    while True:
        message = conn.recv()
        if message is None:
            return
        conn.send(rollout.collect(*message))


class _RemoteWorker:
    def __init__(self, config: PpoConfig, slots: list[str], worker: int) -> None:
        import multiprocessing as mp

        context = mp.get_context("spawn")
        self.conn, child = context.Pipe()
        self.process = context.Process(target=_worker_loop, args=(config, slots, worker, child), daemon=True)
        self.process.start()
        child.close()  # the parent's copy: a worker that dies then reads as EOFError, not a hang

    def send(self, weights: dict[str, Any], iteration: int) -> None:
        self.conn.send((weights, iteration))

    def receive(self) -> dict[str, Any]:
        return self.conn.recv()

    def stop(self) -> None:
        with contextlib.suppress(BrokenPipeError, OSError):
            self.conn.send(None)

    def join(self, deadline: float) -> None:
        self.process.join(timeout=max(deadline - time.monotonic(), 0.0))
        if self.process.is_alive():  # mid-collect after an interrupt: its result is not wanted
            self.process.terminate()
            self.process.join(timeout=1.0)


class PpoFinetuner:
    """Rollouts over `slots`, PPO updates, a judge every `eval_every` iterations; resumable from its folder."""

    def __init__(self, config: PpoConfig, run_dir: Path, resume: bool = False) -> None:
        self.config = config
        self.run_dir = Path(run_dir)
        self.anchor_sha256 = hashlib.sha256(Path(config.init_from).read_bytes()).hexdigest()
        saved = self._read_checkpoint() if resume else None
        self.run_dir.mkdir(parents=True, exist_ok=True)
        torch.set_num_threads(config.num_threads)
        torch.manual_seed(config.seed)
        self.rng = np.random.default_rng(config.seed)
        algo, self.agent = load_agent(self.run_dir / CHECKPOINT_FILE if saved else config.init_from)
        if algo != "san-td3" or self.agent.actor.grid == (0, 0):
            raise ValueError(f"init_from {config.init_from}: PPO fine-tunes a grid student (sanav distill "
                             "--grid-actions), whose scores are a policy over the teacher's commands")
        self.critic = Critic(self.agent.encoder.out_features)
        self.policy_params = [*self.agent.encoder.parameters(), *self.agent.actor.parameters()]
        self.policy_optimizer = torch.optim.Adam(self.policy_params, lr=config.lr, eps=1e-5)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=config.critic_lr, eps=1e-5)
        self.iteration = 0
        self.clock_s = 0.0
        self.best = -1.0
        if saved is not None:
            self.critic.load_state_dict(saved["critic"])
            self.policy_optimizer.load_state_dict(saved["policy_optimizer"])
            self.critic_optimizer.load_state_dict(saved["critic_optimizer"])
            self.rng.bit_generator.state = saved["rng"]["numpy"]
            torch.set_rng_state(saved["rng"]["torch"])
            self.iteration, self.clock_s, self.best = saved["iteration"], saved["wall_clock_s"], saved["best"]
        # Slot i goes to worker i mod workers; episodes in flight are not saved (a resumed run starts new ones).
        shares = [list(config.slots[w::config.workers]) for w in range(config.workers)]
        self.workers: list[Any] = ([RolloutWorker(config, shares[0], 0)] if config.workers == 1 else
                                   [_RemoteWorker(config, share, w) for w, share in enumerate(shares)])

    @property
    def envs(self) -> list[Any]:
        """The in-process worker's envs (one worker only)."""
        return self.workers[0].envs

    def close(self) -> None:
        """Stop the worker processes: every one is told first, then all get one shared 3 s to exit."""
        remote = [worker for worker in self.workers if isinstance(worker, _RemoteWorker)]
        for worker in remote:
            worker.stop()
        deadline = time.monotonic() + 3.0
        for worker in remote:
            worker.join(deadline)

    # -- persistence ---------------------------------------------------------------------------------------
    def _read_checkpoint(self) -> dict[str, Any]:
        path = self.run_dir / CHECKPOINT_FILE
        if not path.is_file():
            raise ValueError(f"resume: no {CHECKPOINT_FILE} in {self.run_dir}")
        saved = torch.load(path, map_location="cpu", weights_only=False)["ppo"]
        mine = {k: v for k, v in asdict(self.config).items() if k not in RESUMABLE_FIELDS}
        defaults = asdict(PpoConfig())
        theirs = {k: saved["config"].get(k, defaults[k]) for k in mine}  # a field added since: its default
        diff = describe_mismatch(json.loads(json.dumps(theirs)), json.loads(json.dumps(mine)))
        if diff:
            raise ValueError(f"resume: {path} was trained with other settings: " + "; ".join(diff))
        if saved.get("init_from_sha256", self.anchor_sha256) != self.anchor_sha256:
            raise ValueError(f"resume: {self.config.init_from} is not the file the run started from (its KL "
                             "anchor): it changed since")
        return saved

    def _save(self, wall_clock_s: float, iteration: int, best: float) -> None:
        extra = {"recipe": "ppo-finetune", "iteration": iteration, "init_from": self.config.init_from}
        save_policy(self.run_dir / "policy.pt", "san-td3", self.agent, extra)
        save_policy(self.run_dir / CHECKPOINT_FILE, "san-td3", self.agent, extra, sections={"ppo": {
            "config": asdict(self.config), "critic": self.critic.state_dict(),
            "policy_optimizer": self.policy_optimizer.state_dict(),
            "critic_optimizer": self.critic_optimizer.state_dict(), "iteration": iteration,
            "wall_clock_s": wall_clock_s, "best": best, "init_from_sha256": self.anchor_sha256,
            "rng": {"numpy": self.rng.bit_generator.state, "torch": torch.get_rng_state()}}})

    # -- rollouts ------------------------------------------------------------------------------------------
    def collect(self) -> tuple[dict[str, Any], Counter]:
        """Every worker's rollout, joined along the env axis worker by worker (worker 0's slots first), with
        GAE."""
        cfg = self.config
        weights = {"encoder": self.agent.encoder.state_dict(), "actor": self.agent.actor.state_dict(),
                   "critic": self.critic.state_dict()}
        if isinstance(self.workers[0], RolloutWorker):
            parts = [self.workers[0].collect(weights, self.iteration)]
        else:
            for worker in self.workers:
                worker.send(weights, self.iteration)
            parts = [worker.receive() for worker in self.workers]
        buffer: dict[str, Any] = {key: np.concatenate([p[key] for p in parts], axis=1)
                                  for key in ("state", "action", "logp", "anchor_logp", "value", "reward", "done", "danger")}
        buffer["obs"] = {key: np.concatenate([p["obs"][key] for p in parts], axis=1) for key in parts[0]["obs"]}
        last_value = np.concatenate([p["last_value"] for p in parts])
        outcomes: Counter = Counter(o for p in parts for o in p["outcomes"])
        buffer["advantage"] = gae(buffer["reward"], buffer["value"], buffer["done"], last_value,
                                  cfg.gamma, cfg.gae_lambda)
        buffer["return"] = buffer["advantage"] + buffer["value"]
        return buffer, outcomes

    # -- updates -------------------------------------------------------------------------------------------
    def update(self, buffer: dict[str, Any], train_policy: bool) -> dict[str, float]:
        cfg = self.config
        obs = {key: value.reshape(-1, *value.shape[2:]) for key, value in buffer["obs"].items()}
        flat = {k: torch.as_tensor(buffer[k].reshape(-1, *buffer[k].shape[2:]))
                for k in ("state", "action", "logp", "anchor_logp", "advantage", "return")}
        total = len(flat["action"])
        stats: dict[str, list[float]] = {"policy_loss": [], "value_loss": [], "kl_anchor": [], "approx_kl": [],
                                         "clip_fraction": [], "entropy": []}
        for _epoch in range(cfg.epochs):
            order = self.rng.permutation(total)
            for start in range(0, total, cfg.minibatch):
                index = order[start:start + cfg.minibatch]
                if len(index) < 2:  # one sample has no advantage spread to normalise by
                    continue
                tensors = obs_to_tensors({key: value[index] for key, value in obs.items()})
                features, logp_all = log_probs(self.agent.encoder, self.agent.actor, tensors, cfg.temperature)
                value = self.critic(features.detach(), flat["state"][index])
                value_loss = F.mse_loss(value, flat["return"][index])
                self.critic_optimizer.zero_grad(set_to_none=True)
                value_loss.backward()
                nn.utils.clip_grad_norm_(self.critic.parameters(), cfg.max_grad_norm)
                self.critic_optimizer.step()
                stats["value_loss"].append(value_loss.item())
                if not train_policy:
                    continue
                advantage = flat["advantage"][index]
                advantage = (advantage - advantage.mean()) / (advantage.std() + 1e-8)
                logp = logp_all.gather(-1, flat["action"][index, None]).squeeze(-1)
                log_ratio = logp - flat["logp"][index]
                ratio = log_ratio.exp()
                surrogate = torch.max(-advantage * ratio, -advantage * ratio.clamp(1 - cfg.clip, 1 + cfg.clip)).mean()
                probs = logp_all.exp()
                anchor = flat["anchor_logp"][index]
                kl_anchor = kl_from_anchor(anchor, logp_all).mean()
                entropy = -torch.where(probs > 0, probs * logp_all, 0.0).sum(-1).mean()
                loss = surrogate + cfg.kl_weight * kl_anchor - cfg.entropy_weight * entropy
                self.policy_optimizer.zero_grad(set_to_none=True)
                loss.backward()
                nn.utils.clip_grad_norm_(self.policy_params, cfg.max_grad_norm)
                self.policy_optimizer.step()
                with torch.no_grad():
                    stats["policy_loss"].append(surrogate.item())
                    stats["kl_anchor"].append(kl_anchor.item())
                    stats["approx_kl"].append(((ratio - 1) - log_ratio).mean().item())
                    stats["clip_fraction"].append(((ratio - 1).abs() > cfg.clip).float().mean().item())
                    stats["entropy"].append(entropy.item())
        return {k: float(np.mean(v)) if v else math.nan for k, v in stats.items()}

    def evaluate(self) -> float:
        """Success of the deployed (best-command) policy on fixed episodes of `eval_scenario`."""
        from policy.evaluation import judge_success

        return judge_success(self.agent, self.config.eval_scenario, self.config.eval_episodes)

    def run(self) -> dict[str, Any]:
        """Iterations until `iterations` or this session's `hours`; Ctrl-C keeps the last whole iteration."""
        from tqdm import tqdm

        from policy.trainer import append_csv_row

        cfg = self.config
        start = time.monotonic()
        budget = cfg.hours * 3600 if cfg.hours else math.inf
        log_path = self.run_dir / "ppo_log.csv"
        stopped_by = "iterations"
        bar = tqdm(total=cfg.iterations, initial=self.iteration, unit="it", file=sys.stderr, desc="ppo")
        try:
            while self.iteration < cfg.iterations:
                if time.monotonic() - start > budget:
                    stopped_by = "hours"
                    break
                t0 = time.monotonic()
                buffer, outcomes = self.collect()
                t1 = time.monotonic()
                stats = self.update(buffer, train_policy=self.iteration >= cfg.critic_warmup_iterations)
                done = self.iteration + 1
                judged = math.nan
                if cfg.eval_every and done % cfg.eval_every == 0:
                    judged = self.evaluate()
                    save_policy(self.run_dir / f"iter{done}_policy.pt", "san-td3", self.agent,
                                {"recipe": "ppo-finetune", "iteration": done, "eval_success": judged})
                wall_clock_s = self.clock_s + time.monotonic() - start
                episodes = sum(outcomes.values())
                row = {"iteration": done, "env_steps": done * cfg.rollout_steps * len(cfg.slots),
                       "episodes": episodes,
                       "success": sum(v for (_s, o), v in outcomes.items() if o == "success") / max(episodes, 1),
                       "outcomes": json.dumps({f"{s}:{o}": v for (s, o), v in sorted(outcomes.items())}),
                       "mean_reward": float(buffer["reward"].mean() / cfg.reward_scale),
                       **({"mean_danger": round(float(buffer["danger"].mean()), 5)} if cfg.danger_weight else {}),
                       **{k: round(v, 5) for k, v in stats.items()},
                       f"eval_success_{cfg.eval_scenario}": judged, "collect_s": round(t1 - t0, 1),
                       "update_s": round(time.monotonic() - t1, 1), "wall_clock_s": round(wall_clock_s, 1)}
                # The checkpoint first, then the iteration counts as done and is logged: a stop in between
                # loses at most this iteration's log row, and a resumed run never logs one twice.
                best = max(self.best, judged) if not math.isnan(judged) else self.best
                self._save(wall_clock_s, done, best)
                self.iteration, self.best = done, best
                append_csv_row(log_path, row)
                print(json.dumps(row), file=sys.stderr, flush=True)
                bar.update(1)
                bar.set_postfix({"success": f"{row['success']:.2f}", "kl": f"{stats['kl_anchor']:.3f}"})
        except KeyboardInterrupt:
            stopped_by = "interrupted"
        finally:
            self.close()
        bar.close()
        self.clock_s += time.monotonic() - start
        summary = {"iterations_done": self.iteration, "best_eval_success": self.best, "stopped_by": stopped_by,
                   "wall_clock_s": self.clock_s}
        (self.run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
        return summary
