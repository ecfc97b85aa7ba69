"""The remote system the agents act in. Importing this package registers the observer's problem
with Gymnasium as ``dfc_ros/RemoteCartPole-v0`` (``envs/gym_env.py``; the entry points are
strings, so nothing more is imported until ``gymnasium.make`` makes one)."""

from gymnasium.envs.registration import register, registry

ENV_ID = "dfc_ros/RemoteCartPole-v0"

if ENV_ID not in registry:  # a second import (or a reload) must not warn about re-registering
    register(id=ENV_ID, entry_point="dfc_ros.envs.gym_env:RemoteCartPoleEnv",
             vector_entry_point="dfc_ros.envs.gym_env:RemoteCartPoleVectorEnv")
