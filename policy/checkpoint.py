"""Self-describing checkpoints: config, versions and weights in one file, checked by name on load.

A checkpoint that does not fit the code (another CNN, no SAN, another depth size) is refused with a message
that says which setting differs, instead of a raw tensor-shape error from `load_state_dict`.
"""

from __future__ import annotations

import dataclasses
import os
import platform
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from policy.networks import NetworkConfig
from policy.san import SanConfig

FORMAT = "sanav-policy"
FORMAT_VERSION = 1
SHIPPED_POLICY = Path(__file__).parent / "shipped" / "san_td3.pt"


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used; the message names the file and what is wrong."""


def versions() -> dict[str, str]:
    import mujoco

    return {"torch": torch.__version__, "mujoco": mujoco.__version__, "numpy": np.__version__,
            "python": platform.python_version()}


def network_config_from_dict(raw: dict[str, Any]) -> NetworkConfig:
    raw = dict(raw)
    san = dict(raw["san"])
    if san.get("ego_sectors") and "ego_mirrored" not in san:
        san["ego_mirrored"] = True  # saved before the map's side was mended: it was trained on the mirrored map
    raw["san"] = SanConfig(**san)
    raw["depth_hw"] = tuple(raw["depth_hw"])
    raw["action_grid"] = tuple(raw.get("action_grid", (0, 0)))
    return NetworkConfig(**raw)


def atomic_torch_save(obj: Any, path: Path) -> None:
    """Write to a temporary file and rename, so a crash never leaves half a checkpoint."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def atomic_savez(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """`np.savez` (uncompressed: seconds for gigabytes) to a temporary file in the same folder, synced, then
    renamed, so a kill mid-write leaves the previous file whole."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes it private; the run folder's other files are not
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def save_policy(path: Path, algo: str, agent, extra: dict[str, Any] | None = None,
                sections: dict[str, Any] | None = None) -> None:
    """The deployable part only (encoder + actor or Q-network) with its config: small, for shipping.
    `sections`: more top-level entries beside it (a training loop's own state), which loading ignores."""
    state = agent.state_dict()
    weights = {k: v for k, v in state.items() if k in ("encoder", "actor", "q_head")}
    atomic_torch_save(
        {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "algo": algo,
            "config": state["config"],
            "weights": weights,
            "versions": versions(),
            "extra": extra or {},
            **(sections or {}),
        },
        path,
    )


def read_policy_file(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"policy {path}: no such file")
    try:
        data = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # torch raises many kinds for a file that is not a checkpoint
        raise CheckpointError(f"policy {path}: not a sanav checkpoint ({type(exc).__name__}: {exc})") from exc
    if not isinstance(data, dict) or data.get("format") not in (FORMAT, "sanav-train"):
        raise CheckpointError(f"policy {path}: not a sanav checkpoint (no 'format: {FORMAT}' header)")
    if data.get("format_version", 0) > FORMAT_VERSION:
        raise CheckpointError(
            f"policy {path}: format version {data['format_version']} is newer than this sanav ({FORMAT_VERSION})"
        )
    return data


def describe_mismatch(saved: dict[str, Any], expected: dict[str, Any], prefix: str = "") -> list[str]:
    """Human-readable differences between two config dicts, by dotted key."""
    out = []
    for key in sorted(set(saved) | set(expected)):
        a, b = saved.get(key, "<missing>"), expected.get(key, "<missing>")
        if isinstance(a, dict) and isinstance(b, dict):
            out.extend(describe_mismatch(a, b, f"{prefix}{key}."))
        elif a != b:
            out.append(f"{prefix}{key}: checkpoint has {a!r}, expected {b!r}")
    return out


def build_agent(algo: str, config: dict[str, Any]):
    """An agent of `algo` built from a checkpoint's config dict."""
    network = network_config_from_dict(config["network"])
    if algo in ("san-td3", "td3"):
        from policy.td3 import TD3Agent, TD3Config

        fields = {f.name for f in dataclasses.fields(TD3Config)}
        return TD3Agent(TD3Config(**{**{k: v for k, v in config.items() if k in fields}, "network": network}))
    if algo == "dqn-san":
        from policy.dqn import DQNAgent, DQNConfig

        fields = {f.name for f in dataclasses.fields(DQNConfig)}
        return DQNAgent(DQNConfig(**{**{k: v for k, v in config.items() if k in fields}, "network": network}))
    from policy.ensemble import ALGO as ENSEMBLE_ALGO

    if algo == ENSEMBLE_ALGO:
        from policy.ensemble import build_ensemble

        try:
            return build_ensemble(config)
        except ValueError as exc:
            raise CheckpointError(f"ensemble: {exc}") from None
    raise CheckpointError(f"algo {algo!r}: expected san-td3, td3, {ENSEMBLE_ALGO} or dqn-san")


def load_agent(path: str | Path, expect_network: NetworkConfig | None = None):
    """(algo, agent) from a policy or training checkpoint, refusing one whose networks differ from expected."""
    data = read_policy_file(path)
    algo = data["algo"]
    if expect_network is not None:
        # Through the dataclass, so a key added since with its default (san.depth_bins) is no mismatch.
        saved = dataclasses.asdict(network_config_from_dict(data["config"]["network"]))
        diff = describe_mismatch(saved, dataclasses.asdict(expect_network))
        if diff:
            raise CheckpointError(f"policy {path} does not fit: " + "; ".join(diff))
    agent = build_agent(algo, data["config"])
    weights = data["weights"] if data["format"] == FORMAT else data["agent"]
    for name, module_state in weights.items():
        module = getattr(agent, name, None)
        if module is None or not hasattr(module, "load_state_dict"):
            continue
        try:
            module.load_state_dict(module_state)
        except RuntimeError as exc:
            raise CheckpointError(f"policy {path}: weights of '{name}' do not fit the networks its config builds ({exc})") from exc
    return algo, agent


class AgentController:
    """A learned agent behind the evaluation harness's Controller interface (deterministic actions)."""

    def __init__(self, agent, name: str = "agent") -> None:
        self.agent = agent
        self.name = name

    def reset(self) -> None:
        """The policy is a function of the observation (its history included): nothing to reset."""

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return self.agent.act(obs)


def load_controller(path: str | Path) -> AgentController:
    """The checkpoint at `path` as a Controller."""
    _algo, agent = load_agent(path)
    return AgentController(agent, name=str(path))
