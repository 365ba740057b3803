"""Several grid students of one recipe deployed as one policy that acts on their averaged command scores.

Why: students distilled from the same teacher with different seeds fit its labels alike but guess
differently where the camera shows too little (an obstacle that left the view, which way round it the
teacher went). A command that every member scores well is more often a safe one than any single member's
pick, the usual gain of an ensemble over its members. Each member is the paper's network (depth CNN + SAN
+ actor) with a grid head (`policy.networks.Actor`); the ensemble adds no weights and learns nothing: its
score of a command is the mean over members of log-softmax of their scores, and it acts with the best one
(the masked stop stays masked). The members run side by side on the same observation, so the ONNX export
(`policy.export`) and the policy service take it as one actor, and one decision costs the members' sum.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

import numpy as np
import torch
from torch import nn

from policy.networks import ActionScaler, Actor, Encoder, NetworkConfig

ALGO = "san-td3-ensemble"


class EnsembleEncoder(nn.Module):
    """The members' encoders on one observation, their features side by side (B, sum of out_features)."""

    def __init__(self, members: Sequence[Encoder]) -> None:
        super().__init__()
        self.members = nn.ModuleList(members)
        self.splits = [m.out_features for m in members]
        self.out_features = sum(self.splits)

    @property
    def config(self) -> NetworkConfig:
        """Every member's network config (they are equal; `EnsembleAgent` checks)."""
        return self.members[0].config

    @property
    def san(self):
        """The first member's SAN: what the export asks of any member (its memories' shapes)."""
        return self.members[0].san

    def forward(self, obs: Mapping[str, torch.Tensor], return_attention: bool = False):
        outputs = [member(obs, return_attention=True) for member in self.members]
        features = torch.cat([f for f, _ in outputs], dim=-1)
        if not return_attention:
            return features
        weights = [w for _, w in outputs]
        # The dashboard shows one attention per history row: the members' mean.
        return features, None if weights[0] is None else torch.stack(weights).mean(dim=0)


class EnsembleActor(nn.Module):
    """The members' grid heads, each on its own encoder's features: mean log-probability per command, the
    best one taken (`Actor.forward`'s pick, the stop mask included)."""

    def __init__(self, members: Sequence[Actor], splits: Sequence[int]) -> None:
        super().__init__()
        self.members = nn.ModuleList(members)
        self.splits = list(splits)
        self.grid = members[0].grid
        self.register_buffer("commands", members[0].commands.clone())
        self.register_buffer("pick_bias", members[0].pick_bias.clone(), persistent=False)

    def logits(self, features: torch.Tensor) -> torch.Tensor:
        """(B, commands): the members' mean log-softmax of their scores."""
        chunks = torch.split(features, self.splits, dim=-1)
        return torch.stack([torch.log_softmax(member.logits(chunk), dim=-1)
                            for member, chunk in zip(self.members, chunks, strict=True)]).mean(dim=0)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.commands[(self.logits(features) + self.pick_bias).argmax(dim=-1)]


def _refuse_unlike(members: Sequence) -> None:
    """Members must be grid students of one network config, else their scores are not of the same commands
    and their inputs not of the same observation."""
    if len(members) < 2:
        raise ValueError(f"an ensemble needs at least 2 members, got {len(members)}")
    first = dataclasses.asdict(members[0].config.network)
    for i, member in enumerate(members):
        if getattr(member.actor, "grid", (0, 0)) == (0, 0):
            raise ValueError(f"member {i}: not a grid student (an ensemble averages command scores; a tanh "
                             "actor has none): distil it with --grid-actions")
        theirs = dataclasses.asdict(member.config.network)
        if theirs != first:
            from policy.checkpoint import describe_mismatch

            diff = describe_mismatch(theirs, first)
            raise ValueError(f"member {i}'s network differs from member 0's: " + "; ".join(
                d.replace("checkpoint has", "it has").replace("expected", "member 0 has") for d in diff))


class EnsembleAgent:
    """What `policy.checkpoint.load_agent` gives for an ensemble file: `act`, `encoder`, `actor`, `config`
    like a `TD3Agent`'s, so the evaluation harness, the export and the policy service need nothing of their
    own. Inference only: there is nothing to train."""

    def __init__(self, members: Sequence) -> None:
        _refuse_unlike(members)
        self.member_configs = [dataclasses.asdict(m.config) for m in members]
        self.config = members[0].config
        """The first member's config; `config.network` is every member's."""
        self.device = torch.device("cpu")
        self.encoder = EnsembleEncoder([m.encoder for m in members]).eval()
        self.actor = EnsembleActor([m.actor for m in members], self.encoder.splits).eval()
        self.scaler = ActionScaler()

    @property
    def size(self) -> int:
        return len(self.member_configs)

    def act(self, obs: Mapping[str, np.ndarray], noise_std: float = 0.0, return_attention: bool = False):
        """As `TD3Agent.act`, deterministic only."""
        from policy.td3 import act_on

        if noise_std:
            raise ValueError("an ensemble acts deterministically: noise_std must be 0")
        return act_on(self.encoder, self.actor, self.scaler, obs, self.device, return_attention)

    def state_dict(self) -> dict[str, object]:
        """What `policy.checkpoint.save_policy` keeps: the members' configs and their weights."""
        return {"config": {"network": dataclasses.asdict(self.config.network), "members": self.member_configs},
                "encoder": self.encoder.state_dict(), "actor": self.actor.state_dict()}


def build_ensemble(config: Mapping[str, object]) -> EnsembleAgent:
    """An ensemble of fresh members from a checkpoint's config (weights loaded after, by `load_agent`)."""
    from policy.checkpoint import build_agent

    members = config.get("members")
    if not isinstance(members, list):
        raise ValueError("an ensemble checkpoint's config has no list of members")
    return EnsembleAgent([build_agent("san-td3", member) for member in members])


def make_ensemble(paths: Sequence[str], out: str) -> EnsembleAgent:
    """`sanav ensemble`: the students at `paths` as one policy file at `out`."""
    from pathlib import Path

    from policy.checkpoint import CheckpointError, load_agent, save_policy

    members = []
    for path in paths:
        algo, agent = load_agent(path)
        if algo != "san-td3":
            raise CheckpointError(f"policy {path}: a {algo} policy, an ensemble takes san-td3 grid students")
        members.append(agent)
    try:
        ensemble = EnsembleAgent(members)
    except ValueError as exc:
        raise CheckpointError(f"ensemble of {', '.join(map(str, paths))}: {exc}") from None
    save_policy(Path(out), ALGO, ensemble, {"members": [str(p) for p in paths]})
    return ensemble
