"""The replay buffer: hand-worked n-step returns, terminated against truncated, the ring,
the memory check, and the real collector's final observations."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rlfoundations.envs import make_env
from rlfoundations.nn import make_actor, make_policy
from rlfoundations.replay import ReplayBuffer, buffer_bytes
from rlfoundations.rollout import Batch, Collector


def one_env_batch(rewards, terminated=(), truncated=(), invalid=()):
    """A (T, 1) batch whose s_t is [t] (so each transition names its steps)."""
    T = len(rewards)
    obs = np.arange(T + 1, dtype=np.float32).reshape(T + 1, 1, 1)
    flags = {name: np.zeros((T, 1), bool) for name in ("terminated", "truncated")}
    for t in terminated:
        flags["terminated"][t] = True
    for t in truncated:
        flags["truncated"][t] = True
    valid = np.ones((T, 1), bool)
    for t in invalid:
        valid[t] = False
    return Batch(obs, np.arange(T, dtype=np.int64).reshape(T, 1),
                 np.asarray(rewards, np.float64).reshape(T, 1), flags["terminated"],
                 flags["truncated"], valid)


def rows(buf: ReplayBuffer):
    n = len(buf)
    return [(float(buf.obs[i, 0]), float(buf.rewards[i]), float(buf.next_obs[i, 0]),
             bool(buf.terminated[i]), float(buf.discounts[i])) for i in range(n)]


def test_one_step_transitions_keep_terminated_and_truncated_apart():
    """A terminal step stores terminated (no bootstrap); a time-limit step does not, and
    bootstraps from its true final observation; the autoreset step after each is skipped."""
    buf = ReplayBuffer(10, 1, (), np.int64, gamma=0.9)
    buf.add(one_env_batch([1.0, 2.0, 0.0, 3.0, 4.0], terminated=[1], truncated=[4],
                          invalid=[2]))
    assert rows(buf) == [(0, 1, 1, False, pytest.approx(0.9)),
                         (1, 2, 2, True, pytest.approx(0.9)),
                         (3, 3, 4, False, pytest.approx(0.9)),
                         (4, 4, 5, False, pytest.approx(0.9))]
    data = buf.sample(64, np.random.default_rng(0))
    v_next = 10.0  # y = R + discount (1 - terminated) V(s'), with V = 10 everywhere
    y = data["rewards"] + data["discounts"] * data["not_done"] * v_next
    for s, target in zip(data["obs"][:, 0].tolist(), y.tolist(), strict=True):
        assert target == pytest.approx({0: 1 + 9, 1: 2, 3: 3 + 9, 4: 4 + 9}[int(s)])


def test_n_step_returns_by_hand():
    """n = 3, gamma = 0.5, rewards 1, 2, 3, 4, the episode terminating at the 4th step:
    s0 -> 1 + 0.5*2 + 0.25*3 = 2.75 to s3 (discount 0.125); then the end flushes s1, s2, s3
    with the rewards left, each to the final observation, terminated."""
    buf = ReplayBuffer(10, 1, (), np.int64, gamma=0.5, n_step=3)
    buf.add(one_env_batch([1.0, 2.0, 3.0, 4.0], terminated=[3]))
    assert rows(buf) == [(0, 2.75, 3, False, 0.125), (1, 2 + 1.5 + 1.0, 4, True, 0.125),
                         (2, 3 + 2.0, 4, True, 0.25), (3, 4, 4, True, 0.5)]


def test_a_truncated_n_step_episode_bootstraps_every_flushed_step():
    buf = ReplayBuffer(10, 1, (), np.int64, gamma=0.5, n_step=3)
    buf.add(one_env_batch([1.0, 2.0], truncated=[1]))
    assert rows(buf) == [(0, 2.0, 2, False, 0.25), (1, 2.0, 2, False, 0.5)]


def test_n_step_queues_wait_across_batches():
    buf = ReplayBuffer(10, 1, (), np.int64, gamma=0.5, n_step=2)
    buf.add(one_env_batch([1.0]))
    assert len(buf) == 0  # its second reward is not in yet
    b = one_env_batch([2.0])
    b.obs[:] += 1  # the next batch continues at s1
    buf.add(b)
    assert rows(buf) == [(0, 2.0, 2, False, 0.25)]


def test_the_ring_keeps_the_last_transitions_and_round_trips():
    buf = ReplayBuffer(3, 1, (), np.int64, gamma=1.0)
    buf.add(one_env_batch([1.0, 2.0, 3.0, 4.0, 5.0]))
    assert len(buf) == 3 and buf.pos == 2
    assert sorted(buf.rewards.tolist()) == [3.0, 4.0, 5.0]
    tensors, state = buf.state()
    again = ReplayBuffer(3, 1, (), np.int64, gamma=1.0)
    again.load(tensors, state)
    assert rows(again) == rows(buf) and again.pos == buf.pos
    with pytest.raises(ValueError, match="does not fit"):
        ReplayBuffer(2, 1, (), np.int64).load(tensors, state)
    with pytest.raises(ValueError, match="does not fit"):
        again.load(tensors, {"pos": 1, "size": 10**9})


def test_the_collector_gives_each_transition_its_true_next_observation():
    """Pendulum's 200-step time limit: at every transition s' is the observation that
    followed s, also at the cut (its final observation, never the reset one)."""
    envs = make_env("Pendulum-v1", 2)
    policy = make_policy(envs.single_observation_space, envs.single_action_space)
    collector = Collector(envs, make_actor(policy, np.random.default_rng(0),
                                           envs.single_action_space), seed=0)
    buf = ReplayBuffer(1000, 3, (1,), np.float32, num_envs=2)
    batch = collector.steps(250)
    buf.add(batch)
    assert len(buf) == batch.num_steps == 2 * 250 - 2  # one autoreset step per env
    assert not buf.terminated[: len(buf)].any()  # Pendulum never terminates
    cut = batch.truncated & batch.valid
    assert cut.sum() == 2
    t, i = np.argwhere(cut)[0]
    final, reset = batch.obs[t + 1, i], batch.obs[t + 2, i]
    stored = buf.obs[: len(buf)]
    k = np.flatnonzero((stored == batch.obs[t, i]).all(1))
    assert len(k) == 1 and np.array_equal(buf.next_obs[k[0]], final)
    assert not np.array_equal(final, reset)
    envs.close()


def test_buffer_bytes_counts_every_array():
    one = ReplayBuffer(1000, 17, (6,), np.float32)
    held = sum(getattr(one, n).nbytes for n in ("obs", "next_obs", "actions", "rewards",
                                                 "terminated", "discounts"))
    assert buffer_bytes(1000, 17, (6,), np.float32) == held


def test_samples_are_tensors_of_the_stored_rows():
    buf = ReplayBuffer(10, 1, (), np.int64, gamma=0.5)
    buf.add(one_env_batch([1.0, 2.0, 3.0]))
    data = buf.sample(32, np.random.default_rng(1), normalize=lambda x: x * 10)
    assert set(data["obs"][:, 0].tolist()) <= {0.0, 10.0, 20.0}
    assert torch.equal(data["next_obs"], data["obs"] + 10)  # normalized both: s' = s + 1
    assert data["actions"].dtype == torch.int64
