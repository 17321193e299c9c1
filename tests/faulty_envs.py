"""Envs that fail on purpose, registered on import so that spawned workers find them by id
("tests.faulty_envs:Raising-v0"): the faults of docs/reliability.md."""

from __future__ import annotations

import os

import gymnasium as gym
import numpy as np


class _Base(gym.Env):
    """CartPole-shaped: obs (4,), 2 actions, reward 1 a step, episodes of 10 steps."""

    metadata = {"render_modes": []}
    fault_after = 10**9

    def __init__(self):
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (4,), np.float32)
        self.action_space = gym.spaces.Discrete(2)
        self.steps = 0  # over the env's life, across episodes
        self.t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(4, np.float32), {}

    def step(self, action):
        self.steps += 1
        self.t += 1
        if self.steps > self.fault_after:
            self.fault()
        return np.zeros(4, np.float32), 1.0, self.t >= 10, False, {}

    def fault(self):
        raise NotImplementedError


class Raising(_Base):
    """Raises after 300 steps (the audit's env)."""

    fault_after = 300

    def fault(self):
        raise RuntimeError("the simulator lost its state after 300 steps")


class Crashing(_Base):
    """Kills its own process after 30 steps (a segfault, the OOM killer)."""

    fault_after = 30

    def fault(self):
        os._exit(17)


class DictObs(_Base):
    def __init__(self):
        super().__init__()
        self.observation_space = gym.spaces.Dict({"x": gym.spaces.Box(-1, 1, (4,))})


for _name, _cls in (("Raising-v0", Raising), ("Crashing-v0", Crashing),
                    ("DictObs-v0", DictObs)):
    if _name not in gym.registry:
        gym.register(_name, entry_point=_cls, max_episode_steps=50)
