"""Rollouts: the policy acts in a batch of N envs; a ``Batch`` of transitions, shapes (T, N).

Gymnasium 1.x vector envs reset an env on the step *after* its episode ended (NEXT_STEP
autoreset): that step ignores the action, returns the reset observation with reward 0 and
belongs to no episode. Such steps are kept in the arrays (so shapes stay (T, N)) and marked
``valid = False``; nothing downstream learns from them or counts them as env steps.

Because the reset observation arrives one step late, ``obs[t + 1]`` after a step with
``terminated | truncated`` is that episode's *final* observation: exactly what a truncated
episode bootstraps from, V(s_T).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from gymnasium.vector import VectorEnv

from rlfoundations.envs.serial import SerialVectorEnv
from rlfoundations.reference import forced


@dataclass
class Batch:
    """T steps of N envs.

    ========== =============== ==========================================================
    field      shape           meaning
    ========== =============== ==========================================================
    obs        (T+1, N, obs)   obs[t] is s_t, seen before step t; obs[T] follows the last
    actions    (T, N[, act])   a_t as sampled (int64; or float32, unclipped for a Gaussian)
    rewards    (T, N)          r_t (float64, as the env returns it)
    terminated (T, N)          the episode ended in a terminal state at step t
    truncated  (T, N)          the episode was cut (time limit) at step t
    valid      (T, N)          False for autoreset steps and steps after an episode
    ========== =============== ==========================================================

    ``episode_returns``/``episode_lengths``/``episode_end_steps`` list the episodes that
    finished in this batch, in the order they finished (end step: valid steps of the batch
    up to and including the episode's last).
    """

    obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    valid: np.ndarray
    episode_returns: list[float] = field(default_factory=list)
    episode_lengths: list[int] = field(default_factory=list)
    episode_end_steps: list[int] = field(default_factory=list)

    @property
    def num_steps(self) -> int:
        """Env transitions in the batch that belong to an episode."""
        return int(self.valid.sum())


class Collector:
    """Steps ``envs`` with ``actor`` and returns ``Batch`` es.

    ``episodes()``: every env plays one whole episode from a fresh reset (REINFORCE);
    ``steps(T)``: T steps of every env, carrying episodes over between calls (A2C, PPO).
    The first reset of the envs uses ``seed``. ``transform`` (obs (..., obs_dim) -> the
    same) is applied to every observation as the envs return it, before the actor sees it
    and the batch stores it: observation normalization (``normalization``).

    One env in a ``SerialVectorEnv`` takes the one-env fast paths (``_one_episode``,
    ``_one_env_steps``); any other vector env, or ``RLF_REFERENCE`` (``rlfoundations.reference``,
    asked per call), their references (``_batched_episodes``, ``_batched_steps``).
    """

    def _one_env(self) -> bool:
        """Whether this call takes a one-env fast path."""
        return self.n == 1 and isinstance(self.envs, SerialVectorEnv) and not forced()

    def __init__(self, envs: VectorEnv, actor, seed: int | None = None,
                 max_episode_steps: int = 100_000,
                 transform: Callable[[np.ndarray], np.ndarray] | None = None):
        self.envs, self.actor, self.seed = envs, actor, seed
        self.transform = transform
        self.n = envs.num_envs
        self.max_episode_steps = int(max_episode_steps)
        self._obs: np.ndarray | None = None
        self._after_done = np.zeros(self.n, dtype=bool)
        self._ep_return = np.zeros(self.n)
        self._ep_length = np.zeros(self.n, dtype=np.int64)

    def _reset(self) -> np.ndarray:
        obs, _ = self.envs.reset(seed=self.seed)
        self.seed = None  # seed once; later resets continue the env's own RNG
        self._after_done[:] = False
        self._ep_return[:] = 0.0
        self._ep_length[:] = 0
        return self._seen(obs)

    def _seen(self, obs) -> np.ndarray:
        """An observation as the envs returned it, transformed, float32."""
        obs = np.asarray(obs, dtype=np.float32)
        return obs if self.transform is None else np.asarray(self.transform(obs), np.float32)

    def _alloc(self, T: int, obs: np.ndarray, action: np.ndarray):
        n = self.n
        return (np.empty((T + 1, *obs.shape), np.float32),
                np.empty((T, *action.shape), action.dtype),
                np.zeros((T, n), np.float64), np.zeros((T, n), bool),
                np.zeros((T, n), bool), np.zeros((T, n), bool))

    def episodes(self, deterministic: bool = False) -> Batch:
        """One episode per env, all started by a reset; steps after an env's end are invalid.

        An episode still running after ``max_episode_steps`` is cut there (truncated).
        """
        if self._one_env():
            return self._one_episode(deterministic)
        return self._batched_episodes(deterministic)

    def _batched_episodes(self, deterministic: bool) -> Batch:
        """``episodes()`` for any vector env (the reference for ``_one_episode``)."""
        obs = self._reset()
        cap = self.max_episode_steps
        act, env_act = self.actor.act(obs, deterministic)
        bufs = self._alloc(min(cap, 1024), obs, np.asarray(act))
        obs_b, act_b, rew_b, term_b, trunc_b, valid_b = bufs
        active = np.ones(self.n, dtype=bool)
        t = 0
        while True:
            if t == len(rew_b):  # grow the buffers (an env without a short time limit)
                bufs = tuple(np.concatenate([x, np.zeros_like(x[: len(rew_b)])]) for x in bufs)
                obs_b, act_b, rew_b, term_b, trunc_b, valid_b = bufs
            obs_b[t], act_b[t], valid_b[t] = obs, act, active
            obs, rew_b[t], term_b[t], trunc_b[t], _ = self.envs.step(env_act)
            obs = self._seen(obs)
            active &= ~(term_b[t] | trunc_b[t])
            t += 1
            if not active.any():
                break
            if t >= cap:
                trunc_b[t - 1] |= active
                break
            act, env_act = self.actor.act(obs, deterministic)
        obs_b[t] = obs
        self._obs = None  # the envs are mid-autoreset: the next collection resets them
        valid = valid_b[:t]
        rewards = np.where(valid, rew_b[:t], 0.0)
        # Episode i ends at its last valid step; order the episodes by when they ended.
        lengths = valid.sum(0)
        order = np.argsort(lengths, kind="stable")
        steps_so_far = np.cumsum(valid.sum(1))
        return Batch(obs_b[: t + 1], act_b[:t], rew_b[:t], term_b[:t], trunc_b[:t], valid,
                     [episode_return(rewards[:, i]) for i in order],
                     [int(lengths[i]) for i in order],
                     [int(steps_so_far[lengths[i] - 1]) for i in order])

    def _one_episode(self, deterministic: bool) -> Batch:
        """``episodes()`` for one env, stepping the Gymnasium env itself: at one env the
        batch bookkeeping (masks, per-step array ops) costs more than a CartPole step, and
        this is the lesson's setting. Same batch, same random numbers, same returns
        (tests/test_on_policy_path.py compares the two)."""
        assert isinstance(self.envs, SerialVectorEnv)
        env = self.envs.envs[0]
        obs, _ = env.reset(seed=self.seed)
        obs = self._seen(obs)
        self.seed, self._obs = None, None
        cap = self.max_episode_steps
        obs_b = np.empty((min(cap, 1024) + 1, 1, *np.shape(obs)), np.float32)
        actions, rewards = [], []
        terminated = truncated = False
        t = 0
        while not (terminated or truncated):
            if t + 1 == len(obs_b):
                obs_b = np.concatenate([obs_b, np.empty_like(obs_b)])
            obs_b[t, 0] = obs
            a, env_a = self.actor.act(obs_b[t], deterministic)
            obs, r, terminated, truncated, _ = env.step(env_a[0])
            obs = self._seen(obs)
            actions.append(a[0])
            rewards.append(r)
            t += 1
            truncated = truncated or (t >= cap and not terminated)
        obs_b[t, 0] = obs
        term_b = np.zeros((t, 1), bool)
        trunc_b = np.zeros((t, 1), bool)
        term_b[-1], trunc_b[-1] = terminated, truncated
        rew = np.asarray(rewards, np.float64)[:, None]
        return Batch(obs_b[: t + 1], np.asarray(actions)[:, None], rew, term_b, trunc_b,
                     np.ones((t, 1), bool), [episode_return(rew[:, 0])], [t], [t])

    def steps(self, T: int) -> Batch:
        """``T`` steps of each env (T * N transitions, autoreset steps marked invalid)."""
        if self._one_env():
            return self._one_env_steps(T)
        return self._batched_steps(T)

    def _one_env_steps(self, T: int) -> Batch:
        """``steps(T)`` for one env, with its bookkeeping in Python scalars instead of (1,)
        arrays: at one MuJoCo env (the Zoo's setting) the batched loop's dozen numpy calls a
        step cost about as much as the policy's forward. Same batch, same random numbers,
        same carried episodes (tests/test_on_policy_path.py compares the two)."""
        assert isinstance(self.envs, SerialVectorEnv)
        obs = self._reset() if self._obs is None else self._obs
        act, env_act = self.actor.act(obs)
        obs_b, act_b, rew_b, term_b, trunc_b, valid_b = self._alloc(T, obs, np.asarray(act))
        returns, lengths, ends = [], [], []
        after_done = bool(self._after_done[0])
        ep_return, ep_length = float(self._ep_return[0]), int(self._ep_length[0])
        counted = 0
        step_one = self.envs.step_one
        for t in range(T):
            valid = not after_done
            obs_b[t], act_b[t], valid_b[t, 0] = obs, act, valid
            o, r, term, trunc = step_one(env_act[0])
            obs = self._seen(np.asarray(o)[None])
            rew_b[t, 0], term_b[t, 0], trunc_b[t, 0] = r, term, trunc
            if valid:
                ep_return += float(rew_b[t, 0])
                ep_length += 1
                counted += 1
            after_done = bool(valid and (term or trunc))
            if after_done:
                returns.append(ep_return)
                lengths.append(ep_length)
                ends.append(counted)
                ep_return, ep_length = 0.0, 0
            if t + 1 < T:
                act, env_act = self.actor.act(obs)
        obs_b[T] = obs
        self._obs = obs
        self._after_done[0] = after_done
        self._ep_return[0], self._ep_length[0] = ep_return, ep_length
        return Batch(obs_b, act_b, rew_b, term_b, trunc_b, valid_b, returns, lengths, ends)

    def _batched_steps(self, T: int) -> Batch:
        """``steps(T)`` for any vector env (the reference for ``_one_env_steps``)."""
        obs = self._reset() if self._obs is None else self._obs
        act, env_act = self.actor.act(obs)
        obs_b, act_b, rew_b, term_b, trunc_b, valid_b = self._alloc(T, obs, np.asarray(act))
        returns, lengths, ends = [], [], []
        counted = 0
        for t in range(T):
            valid = ~self._after_done
            obs_b[t], act_b[t], valid_b[t] = obs, act, valid
            obs, r, term, trunc, _ = self.envs.step(env_act)
            obs = self._seen(obs)
            rew_b[t], term_b[t], trunc_b[t] = r, term, trunc
            self._ep_return += np.where(valid, r, 0.0)
            self._ep_length += valid
            counted += int(valid.sum())
            done = (term_b[t] | trunc_b[t]) & valid
            if done.any():
                for i in np.flatnonzero(done):
                    returns.append(float(self._ep_return[i]))
                    lengths.append(int(self._ep_length[i]))
                    ends.append(counted)
                self._ep_return[done] = 0.0
                self._ep_length[done] = 0
            self._after_done = done
            if t + 1 < T:
                act, env_act = self.actor.act(obs)
        obs_b[T] = obs
        self._obs = obs
        return Batch(obs_b, act_b, rew_b, term_b, trunc_b, valid_b, returns, lengths, ends)


def episode_return(rewards: np.ndarray) -> float:
    """sum_t r_t of one episode's rewards (T,), in float64, always in the same order (numpy's
    pairwise sum of a contiguous copy), so every collection path logs the same number."""
    return float(np.add.reduce(np.ascontiguousarray(rewards, dtype=np.float64)))


def concat_envs(batches: list[Batch]) -> Batch:
    """Episodic batches side by side: (T_max, N_1 + N_2 + ...), the short ones padded with
    invalid steps (observations padded by repeating the last, so every value stays finite)."""
    T = max(b.rewards.shape[0] for b in batches)

    def pad(x: np.ndarray, rows: int, mode: Literal["edge", "constant"]) -> np.ndarray:
        widths = [(0, rows - x.shape[0])] + [(0, 0)] * (x.ndim - 1)
        return np.pad(x, widths, mode=mode)

    fields = {"obs": np.concatenate([pad(b.obs, T + 1, "edge") for b in batches], axis=1)}
    for name in ("actions", "rewards", "terminated", "truncated", "valid"):
        fields[name] = np.concatenate([pad(getattr(b, name), T, "constant") for b in batches],
                                      axis=1)
    returns, lengths, ends = _episodes(batches)
    return Batch(**fields, episode_returns=returns, episode_lengths=lengths,
                 episode_end_steps=ends)


def concat_time(batches: list[Batch]) -> Batch:
    """Batches of the same envs one after another: (T_1 + T_2 + ..., N), the episodes in
    order (their end steps counted from the first batch's start)."""
    if len(batches) == 1:
        return batches[0]
    fields = {"obs": np.concatenate([b.obs[:-1] for b in batches] + [batches[-1].obs[-1:]])}
    for name in ("actions", "rewards", "terminated", "truncated", "valid"):
        fields[name] = np.concatenate([getattr(b, name) for b in batches])
    returns, lengths, ends = _episodes(batches)
    return Batch(**fields, episode_returns=returns, episode_lengths=lengths,
                 episode_end_steps=ends)


def _episodes(batches: list[Batch]) -> tuple[list[float], list[int], list[int]]:
    """The episodes of ``batches`` in order (returns, lengths, end steps), the end steps
    counted from the first batch's start (each batch's valid steps before it added)."""
    offsets = np.cumsum([0] + [b.num_steps for b in batches])
    return ([r for b in batches for r in b.episode_returns],
            [n for b in batches for n in b.episode_lengths],
            [int(o + e) for b, o in zip(batches, offsets, strict=False)
             for e in b.episode_end_steps])
