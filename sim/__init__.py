"""MuJoCo worlds of the paper; importing this package registers `sanav/CrowdNav-v0` with Gymnasium."""

import gymnasium as gym

ENV_ID = "sanav/CrowdNav-v0"

if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="sim.env:CrowdNavEnv", max_episode_steps=None)
