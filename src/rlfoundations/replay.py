"""The replay buffer of the off-policy family: a ring of the last transitions, in numpy.

Each entry is one (n-step) transition

    (s_t, a_t, R_t = sum_{k<m} gamma^k r_{t+k}, s_{t+m}, terminated, discount = gamma^m)

with m = n (``n_step``), or fewer where the episode ended first, so that every learner
forms its target the same way, the lesson's Bellman backup on a sample:

    y = R_t + discount * (1 - terminated) * V(s_{t+m})

``terminated`` and ``truncated`` are kept apart, as the lesson's MDP asks: an episode that
reached a terminal state has V = 0 after it, while one cut by a time limit did not end the
MDP, and bootstraps from V of its final observation (which the collector returns as
``obs[t + 1]``, ``rlfoundations.rollout``). So only ``terminated`` is stored; a truncated
step is a transition like any other, with its true final observation as s'.

Observations are stored as the envs returned them; observation normalization (when on)
is applied when a minibatch is sampled, with the statistics of that time.

Why by hand: Stable-Baselines3's and TorchRL's buffers belong to their frameworks (their
env wrappers, their tensordicts); this one is a few numpy arrays with no framework.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from rlfoundations.rollout import Batch

STORED = ("obs", "next_obs", "actions", "rewards", "terminated", "discounts")


def buffer_bytes(capacity: int, obs_dim: int, action_shape: tuple[int, ...],
                 action_dtype: Any) -> int:
    """The memory a buffer of ``capacity`` transitions holds once full, in bytes."""
    per = (2 * obs_dim * 4 + int(np.prod(action_shape, dtype=np.int64))
           * np.dtype(action_dtype).itemsize + 4 + 1 + 4)
    return int(capacity) * int(per)


class ReplayBuffer:
    """The last ``capacity`` transitions of ``num_envs`` envs, n-step returns built as the
    steps arrive (a transition waits in its env's queue until its n rewards are in, or its
    episode ends, which flushes the queue)."""

    def __init__(self, capacity: int, obs_dim: int, action_shape: tuple[int, ...],
                 action_dtype: Any, num_envs: int = 1, gamma: float = 0.99, n_step: int = 1):
        if capacity < 1 or n_step < 1:
            raise ValueError(f"capacity and n_step must be >= 1, got {capacity}, {n_step}")
        self.capacity, self.gamma, self.n_step = int(capacity), float(gamma), int(n_step)
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.actions = np.zeros((capacity, *action_shape), action_dtype)
        self.rewards = np.zeros(capacity, np.float32)
        self.terminated = np.zeros(capacity, bool)
        self.discounts = np.zeros(capacity, np.float32)
        self.pos = 0  # where the next transition goes
        self.size = 0
        # per env, the steps whose n-step return is not complete yet: (s, a, r)
        self.pending: list[list[tuple[np.ndarray, np.ndarray, float]]] = [
            [] for _ in range(num_envs)]

    def __len__(self) -> int:
        return self.size

    # ------------------------------------------------------------------ adding
    def add(self, batch: Batch) -> None:
        """Every valid step of ``batch`` (T, N), in time order."""
        for t in range(batch.rewards.shape[0]):
            valid = batch.valid[t]
            if not valid.any():
                continue
            self.add_step(batch.obs[t], batch.actions[t], batch.rewards[t], batch.obs[t + 1],
                          batch.terminated[t], batch.truncated[t], valid)

    def add_step(self, obs: np.ndarray, actions: np.ndarray, rewards: np.ndarray,
                 next_obs: np.ndarray, terminated: np.ndarray, truncated: np.ndarray,
                 valid: np.ndarray) -> None:
        """One step of N envs (arrays (N, ...)); the envs where ``valid`` is False are skipped."""
        if self.n_step == 1:
            rows = np.flatnonzero(valid)
            self._write(obs[rows], actions[rows], rewards[rows], next_obs[rows],
                        terminated[rows], np.full(len(rows), self.gamma, np.float32))
            return
        for i in np.flatnonzero(valid):
            queue = self.pending[i]
            queue.append((obs[i].copy(), np.array(actions[i]), float(rewards[i])))
            if terminated[i] or truncated[i]:
                while queue:  # the episode ended: every waiting step is complete
                    self._emit(queue, next_obs[i], bool(terminated[i]))
            elif len(queue) == self.n_step:
                self._emit(queue, next_obs[i], False)

    def _emit(self, queue: list, next_obs: np.ndarray, terminated: bool) -> None:
        """The oldest waiting step as a transition: R = sum_k gamma^k r_k over the queue,
        discount gamma^len(queue), s' = ``next_obs``."""
        rewards = [r for _, _, r in queue]
        ret = 0.0
        for r in reversed(rewards):
            ret = r + self.gamma * ret
        s, a, _ = queue.pop(0)
        self._write(s[None], a[None], np.array([ret]), next_obs[None], np.array([terminated]),
                    np.array([self.gamma ** len(rewards)], np.float32))

    def _write(self, obs, actions, rewards, next_obs, terminated, discounts) -> None:
        """Rows into the ring at ``pos`` (wrapping around; of more rows than the capacity,
        the last ``capacity``)."""
        m = len(rewards)
        if m == 0:
            return
        if m > self.capacity:
            obs, actions, rewards, next_obs, terminated, discounts = (
                x[-self.capacity:] for x in (obs, actions, rewards, next_obs, terminated,
                                             discounts))
            m = self.capacity
        idx = (self.pos + np.arange(m)) % self.capacity
        self.obs[idx], self.next_obs[idx], self.actions[idx] = obs, next_obs, actions
        self.rewards[idx], self.terminated[idx], self.discounts[idx] = (rewards, terminated,
                                                                        discounts)
        self.pos = (self.pos + m) % self.capacity
        self.size = min(self.size + m, self.capacity)

    # ------------------------------------------------------------------ sampling
    def sample(self, batch_size: int, rng: np.random.Generator,
               normalize=None) -> dict[str, torch.Tensor]:
        """``batch_size`` transitions drawn uniformly (with replacement) as torch tensors;
        ``normalize`` (obs -> obs) is applied to s and s'."""
        idx = rng.integers(0, self.size, size=batch_size)
        obs, next_obs = self.obs[idx], self.next_obs[idx]
        if normalize is not None:
            obs, next_obs = normalize(obs), normalize(next_obs)
        return {"obs": torch.from_numpy(obs), "next_obs": torch.from_numpy(next_obs),
                "actions": torch.from_numpy(self.actions[idx]),
                "rewards": torch.from_numpy(self.rewards[idx]),
                "not_done": torch.from_numpy(1.0 - self.terminated[idx].astype(np.float32)),
                "discounts": torch.from_numpy(self.discounts[idx])}

    # ------------------------------------------------------------------ checkpoints
    def state(self) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
        """(tensors of the filled rows, the ring's position and size). The steps waiting for
        their n-step return are not kept: a resumed run restarts its envs from a reset, which
        cuts the episode they belong to."""
        tensors = {f"replay.{name}": torch.from_numpy(np.ascontiguousarray(
            getattr(self, name)[: self.size])) for name in STORED}
        return tensors, {"pos": self.pos, "size": self.size}

    def load(self, tensors: dict[str, torch.Tensor], state: dict[str, Any]) -> None:
        """Restore what :meth:`state` returned (a buffer of other shapes: ValueError)."""
        size, pos = state["size"], state["pos"]
        if not (isinstance(size, int) and isinstance(pos, int) and 0 <= size <= self.capacity
                and 0 <= pos < self.capacity and (size == self.capacity or pos == size)):
            raise ValueError(f"a replay buffer of {size!r} transitions at {pos!r} does not "
                             f"fit buffer_size {self.capacity}")
        for name in STORED:
            array = getattr(self, name)
            value = tensors[f"replay.{name}"].numpy()
            if value.shape != (size, *array.shape[1:]) or value.dtype != array.dtype:
                raise ValueError(f"replay.{name} is {value.dtype}{list(value.shape)}, the "
                                 f"buffer holds {array.dtype}{[size, *array.shape[1:]]}")
            array[:size] = value
        self.pending = [[] for _ in self.pending]
        self.pos, self.size = pos, size
