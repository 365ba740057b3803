"""The hil profile's CAN side in one process: the MuJoCo-backed devices and the real driver nodes.

python-can's virtual bus connects only buses of one process (its channels are in-process queues), and the
interfaces that cross processes without hardware either need root and a kernel module (vcan) or send UDP
multicast (`udp_multicast`), which leaves loopback. So in hil one process holds the rig
(`drivers.sim_devices.HilRig`: motor controller + ranger sharing one `World`) and unchanged `BaseNode` and
`UltrasonicNode` objects, configured by the profile's own `[nodes.base]` and `[nodes.ultrasonic]`
(`interface = "virtual"`, one channel). Everything else talks to it over zenoh, as it would to the robot.

Each tick steps the rig, then spins each driver once without waiting: frames are read the tick they are sent.
The node publishes heartbeats and liveliness tokens for "base" and "ultrasonic" too, from this same loop, so
monitors see the node set of the real robot. Options (`[nodes.hil_rig]`, all optional): the rig's `scenario`,
`robot_xy`, `robot_yaw`, `target_xy`, `noise` / `seed` (sensor noise), `rate_hz` (default 100: the rig must
be stepped faster than its 20 ms encoder cycle).

Run it with `sanav node drivers.hil_rig_node:HilRigNode --profile hil`.
"""

from __future__ import annotations

import os
import time
from collections.abc import Mapping
from typing import Any

import msgspec
import numpy as np

from drivers.base.node import BaseNode, parse_bus_options
from drivers.sim_devices import HilRig, open_world
from drivers.ultrasonic.node import UltrasonicNode
from robot.messages import Heartbeat
from robot.runtime import Node, NodeContext
from robot.session import TypedPublisher
from robot.topics import HEARTBEAT, liveliness_key


class HilRigOptions(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    scenario: str = "empty"
    robot_xy: tuple[float, float] = (-1.0, 0.0)
    robot_yaw: float = 0.0
    target_xy: tuple[float, float] = (2.0, 2.0)
    noise: bool = True
    seed: int = 0
    rate_hz: float = 100.0


class HilRigNode(Node):
    """Simulated motor controller and ranger on a virtual CAN channel, with the real drivers on it."""

    name = "hil_rig"
    rate_key = "base_hz"
    SUB_NODES = ("base", "ultrasonic")

    def __init__(self, options: Mapping[str, Any] | None = None) -> None:
        super().__init__(options)
        try:
            self.config = msgspec.convert(self.options, HilRigOptions)
        except msgspec.ValidationError as exc:
            raise ValueError(f"[nodes.hil_rig]: {exc}") from None
        self.options["rate_hz"] = self.config.rate_hz  # the runtime takes the loop rate from here
        self.rig: HilRig | None = None
        self.base: BaseNode | None = None
        self.ultrasonic: UltrasonicNode | None = None
        self._heartbeats: dict[str, TypedPublisher] = {}
        self._tokens: list[Any] = []

    def setup(self, ctx: NodeContext) -> None:
        base_options, ranger_options = ctx.profile.node_options("base"), ctx.profile.node_options("ultrasonic")
        base_bus, ranger_bus = parse_bus_options(base_options, "base"), parse_bus_options(ranger_options, "ultrasonic")
        if base_bus.interface != "virtual" or ranger_bus.interface != "virtual":
            raise ValueError("the hil rig needs [nodes.base] and [nodes.ultrasonic] on interface = \"virtual\"")
        if base_bus.channel != ranger_bus.channel:
            raise ValueError(f"base ({base_bus.channel!r}) and ultrasonic ({ranger_bus.channel!r}) share one bus")
        cfg = self.config
        world = open_world(robot_xy=cfg.robot_xy, robot_yaw=cfg.robot_yaw, target_xy=cfg.target_xy,
                           scenario=cfg.scenario)
        rng = np.random.default_rng(cfg.seed) if cfg.noise else None
        self.rig = HilRig(base_bus.channel, world, time.monotonic, rng)
        self.base, self.ultrasonic = BaseNode(base_options), UltrasonicNode(ranger_options)
        for node in (self.base, self.ultrasonic):
            node.warn_virtual = False
            node.setup(ctx)
        for name in self.SUB_NODES:
            self._heartbeats[name] = TypedPublisher(ctx.session, HEARTBEAT, ctx.robot, name)
            self._tokens.append(ctx.session.liveliness().declare_token(liveliness_key(ctx.robot, name)))

    def step(self, ctx: NodeContext) -> None:
        assert self.rig is not None and self.base is not None and self.ultrasonic is not None
        self.rig.step()
        self.base.spin(ctx, 0.0)
        self.ultrasonic.spin(ctx, 0.0)
        schedule = ctx.schedule
        every = max(1, round(ctx.rate_hz / ctx.profile.rates.heartbeat_hz))
        if schedule is not None and (schedule.ticks - 1) % every == 0:
            for name, publisher in self._heartbeats.items():
                publisher.put(Heartbeat(node=name, loop_seq=schedule.ticks, period_s=schedule.period_s,
                                        overruns=schedule.overruns, pid=os.getpid()))

    def teardown(self, ctx: NodeContext) -> None:
        for node in (self.base, self.ultrasonic):
            if node is not None and node.driver is not None:
                node.teardown(ctx)
        for token in self._tokens:
            token.undeclare()
        for publisher in self._heartbeats.values():
            publisher.undeclare()
        if self.rig is not None:
            self.rig.close()
            self.rig.world.close()
