"""`sanav export`: the deployed actor (depth CNN + SAN + TD3 actor head) as an ONNX model.

The exported graph takes the observation arrays the policy service builds and returns the raw command
(v m/s, w rad/s), so a robot can run it with onnxruntime and no torch.
"""

from __future__ import annotations

import io
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from policy.checkpoint import CheckpointError, load_agent
from policy.networks import OBS_KEYS, ActionScaler
from policy.san import attention_to_history

INPUT_NAMES = list(OBS_KEYS[:5])
"""The paper network's inputs; a network with a depth memory also takes `depth_history`, one with a target
memory `target_memory` (`input_names`)."""
OUTPUT_NAME = "action"
ATTENTION_NAME = "attention"


def has_depth_memory(agent) -> bool:
    san = agent.encoder.san
    return san is not None and san.config.depth_bins > 0


def has_target_memory(agent) -> bool:
    san = agent.encoder.san
    return san is not None and san.config.target_memory


def input_names(agent) -> list[str]:
    """The observation arrays `agent`'s exported actor takes, in order."""
    return [*INPUT_NAMES, *(["depth_history"] if has_depth_memory(agent) else []),
            *(["target_memory"] if has_target_memory(agent) else [])]


class ExportedActor(nn.Module):
    """Observation tensors in, raw action out (and, `with_attention`, the SAN's attention per history row, as
    `TD3Agent.act(..., return_attention=True)` gives it to the dashboard); what runs on the robot."""

    def __init__(self, encoder: nn.Module, actor: nn.Module, with_attention: bool = False,
                 names: list[str] | None = None) -> None:
        super().__init__()
        self.names = names or list(INPUT_NAMES)
        """The inputs' names in order (`input_names`)."""
        self.encoder = encoder
        self.actor = actor
        self.with_attention = with_attention
        scaler = ActionScaler()
        self.register_buffer("centre", torch.as_tensor(scaler.centre, dtype=torch.float32))
        self.register_buffer("half_range", torch.as_tensor(scaler.half_range, dtype=torch.float32))

    def forward(self, *inputs: torch.Tensor):
        obs = dict(zip(self.names, inputs, strict=True))
        features, weights = self.encoder(obs, return_attention=True)
        action = self.centre + self.actor(features).clamp(-1.0, 1.0) * self.half_range
        if not self.with_attention:
            return action
        return action, attention_to_history(weights, obs["history_mask"])


def example_inputs(agent, batch: int = 1) -> tuple[torch.Tensor, ...]:
    cfg = agent.encoder.config
    h, w = cfg.depth_hw
    n = cfg.history_len
    generator = torch.Generator().manual_seed(0)
    mask = torch.ones(batch, n)
    mask[:, : n // 2] = 0.0
    inputs = (
        torch.rand(batch, h, w, generator=generator) * cfg.depth_max_m,
        torch.rand(batch, 7, generator=generator),
        torch.rand(batch, n, 3, generator=generator) * 2 - 1,
        torch.rand(batch, n, 2, generator=generator),
        mask,
    )
    if has_depth_memory(agent):
        inputs += (torch.rand(batch, n, cfg.san.depth_bins, generator=generator),)
    if has_target_memory(agent):
        inputs += (torch.rand(batch, 4, generator=generator) * 2 - 1,)
    return inputs


def actor_onnx(algo: str, agent, out: str | Path | io.BytesIO, with_attention: bool = False) -> None:
    """Write `agent`'s deployed actor as ONNX to a path or a buffer (batch dimension dynamic)."""
    from policy.ensemble import ALGO as ENSEMBLE_ALGO

    if algo not in ("san-td3", "td3", ENSEMBLE_ALGO):
        raise CheckpointError(f"export supports san-td3, td3 and {ENSEMBLE_ALGO} actors, not {algo}")
    with_attention = with_attention and agent.encoder.san is not None
    model = ExportedActor(agent.encoder, agent.actor, with_attention, input_names(agent)).eval()
    outputs = [OUTPUT_NAME, ATTENTION_NAME] if with_attention else [OUTPUT_NAME]
    names = input_names(agent)
    dynamic = {name: {0: "batch"} for name in [*names, *outputs]}
    with torch.no_grad(), warnings.catch_warnings():
        # The TorchScript exporter is deprecated in favour of dynamo's; it is the one that needs no onnxscript.
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(
            model, example_inputs(agent, 2), out if isinstance(out, io.BytesIO) else str(out),
            input_names=names, output_names=outputs, dynamic_axes=dynamic, opset_version=17, dynamo=False,
        )


def export_onnx(policy_path: str | Path, out_path: str | Path) -> Path:
    """Write the actor of a san-td3 / td3 policy checkpoint to ONNX (batch dimension dynamic)."""
    algo, agent = load_agent(policy_path)
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    try:
        actor_onnx(algo, agent, out_path)
    except CheckpointError as exc:
        raise CheckpointError(f"policy {policy_path}: {exc}") from None
    return out_path


def compare_with_torch(policy_path: str | Path, onnx_path: str | Path, batch: int = 8) -> float:
    """Largest absolute difference between onnxruntime and torch actions on random observations."""
    import onnxruntime as ort

    _algo, agent = load_agent(policy_path)
    model = ExportedActor(agent.encoder, agent.actor, names=input_names(agent)).eval()
    inputs = example_inputs(agent, batch)
    with torch.no_grad():
        expected = model(*inputs).numpy()
    session = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    got = session.run([OUTPUT_NAME], {name: t.numpy() for name, t in zip(input_names(agent), inputs, strict=True)})[0]
    return float(np.max(np.abs(got - expected)))
