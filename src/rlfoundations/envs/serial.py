"""``SerialVectorEnv``: a lean loop over a few Gymnasium envs, with NEXT_STEP autoreset.

Why by hand: Gymnasium's SyncVectorEnv copies and re-stacks every observation and merges
info dicts on each step; at one CartPole env that cost several times the env's own step
(benchmarks/env_throughput.py), so it dominated the lesson's one-env REINFORCE. This
class keeps SyncVectorEnv's semantics (seeding seed + i, NEXT_STEP autoreset: the step
after an episode ends resets that env and returns reward 0) and drops the infos.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space


class SerialVectorEnv(VectorEnv):
    def __init__(self, env_fns: Sequence[Callable[[], gym.Env]]):
        self.envs = [fn() for fn in env_fns]
        self.num_envs = len(self.envs)
        first = self.envs[0]
        self.single_observation_space = first.observation_space
        self.single_action_space = first.action_space
        self.observation_space = batch_space(first.observation_space, self.num_envs)
        self.action_space = batch_space(first.action_space, self.num_envs)
        self.metadata = {**first.metadata, "autoreset_mode": AutoresetMode.NEXT_STEP}
        self.render_mode = first.render_mode
        self.spec = first.spec
        n = self.num_envs
        self._obs = np.zeros((n, *(first.observation_space.shape or ())),
                             first.observation_space.dtype)
        self._rewards = np.zeros(n)
        self._terminated = np.zeros(n, dtype=bool)
        self._truncated = np.zeros(n, dtype=bool)
        self._autoreset = np.zeros(n, dtype=bool)

    def reset(self, *, seed: int | list[int | None] | None = None, options: dict | None = None):
        if seed is None or isinstance(seed, int):
            seeds = [None if seed is None else seed + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
        for i, env in enumerate(self.envs):
            self._obs[i], _ = env.reset(seed=seeds[i], options=options)
        self._autoreset[:] = False
        return self._obs.copy(), {}

    def step(self, actions):
        for i, env in enumerate(self.envs):
            if self._autoreset[i]:
                self._obs[i], _ = env.reset()
                self._rewards[i] = 0.0
                self._terminated[i] = self._truncated[i] = False
            else:
                (self._obs[i], self._rewards[i], self._terminated[i], self._truncated[i],
                 _) = env.step(actions[i])
        np.logical_or(self._terminated, self._truncated, out=self._autoreset)
        return (self._obs.copy(), self._rewards.copy(), self._terminated.copy(),
                self._truncated.copy(), {})

    def step_one(self, action):
        """``step`` of env 0 unbatched, for a one-env collector: (obs, reward, terminated,
        truncated), the same NEXT_STEP autoreset, without the batch arrays and their copies."""
        env = self.envs[0]
        if self._autoreset[0]:
            obs, _ = env.reset()
            reward, terminated, truncated = 0.0, False, False
        else:
            obs, reward, terminated, truncated, _ = env.step(action)
        self._autoreset[0] = terminated or truncated
        return obs, reward, terminated, truncated

    def rng_states(self) -> list:
        """Each env's numpy Generator state (JSON-able), for checkpoints."""
        return [env.unwrapped.np_random.bit_generator.state for env in self.envs]

    def set_rng_states(self, states: list) -> None:
        for env, state in zip(self.envs, states, strict=True):
            env.unwrapped.np_random.bit_generator.state = state

    def render(self):
        return self.envs[0].render()

    def close_extras(self, **kwargs) -> None:
        for env in self.envs:
            env.close()
