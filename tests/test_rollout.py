import gymnasium as gym
import numpy as np

from rlfoundations.envs.serial import SerialVectorEnv
from rlfoundations.rollout import Collector, concat_envs
from tests.conftest import CountingEnv


class FixedActor:
    """Always action 0; the env ignores it."""

    def act(self, obs, deterministic=False):
        a = np.zeros(len(obs), dtype=np.int64)
        return a, a


def counting_envs(lengths, limit=None):
    def make(n, i):
        def thunk():
            env = CountingEnv(length=n, offset=i, terminate=limit is None)
            return gym.wrappers.TimeLimit(env, limit) if limit else env
        return thunk
    return SerialVectorEnv([make(n, i) for i, n in enumerate(lengths)])


def test_steps_mark_next_step_autoreset_invalid():
    # env 0: episodes of 2 steps. Steps: r=1, r=2 (done), autoreset (invalid), r=1, r=2 (done)
    c = Collector(counting_envs([2]), FixedActor(), seed=0)
    b = c.steps(5)
    np.testing.assert_array_equal(b.valid[:, 0], [True, True, False, True, True])
    np.testing.assert_array_equal(b.rewards[:, 0], [1, 2, 0, 1, 2])
    assert b.episode_returns == [3.0, 3.0] and b.episode_lengths == [2, 2]
    assert b.episode_end_steps == [2, 4]
    assert b.num_steps == 4
    # obs[t + 1] after the done step is the final observation (t = 2), not the reset one
    assert b.obs[2, 0, 0] == 2.0 and b.obs[3, 0, 0] == 0.0
    # the next batch starts with the autoreset step of the episode that ended last
    b2 = c.steps(2)
    np.testing.assert_array_equal(b2.valid[:, 0], [False, True])


def test_steps_carry_episodes_across_batches():
    c = Collector(counting_envs([3, 5]), FixedActor(), seed=0)
    returns = []
    for _ in range(4):
        returns += c.steps(3).episode_returns
    # 12 steps: env 0 (length 3, 4 steps a cycle) ends 3 episodes, env 1 (6 a cycle) 2
    assert sorted(returns) == [6.0, 6.0, 6.0, 15.0, 15.0]


def test_episodes_one_per_env_then_invalid():
    c = Collector(counting_envs([2, 4]), FixedActor(), seed=0)
    b = c.episodes()
    assert b.rewards.shape == (4, 2)
    np.testing.assert_array_equal(b.valid, [[1, 1], [1, 1], [0, 1], [0, 1]])
    assert b.episode_returns == [3.0, 10.0]  # in the order they finished
    assert b.episode_end_steps == [4, 6]
    assert b.num_steps == 6
    # the next call starts fresh episodes from a reset
    assert c.episodes().episode_returns == [3.0, 10.0]


def test_episodes_truncated_by_time_limit_are_flagged():
    c = Collector(counting_envs([99], limit=3), FixedActor(), seed=0)
    b = c.episodes()
    np.testing.assert_array_equal(b.truncated[:, 0], [False, False, True])
    assert not b.terminated.any()
    assert b.obs[3, 0, 0] == 3.0  # the final observation, to bootstrap from


def test_episodes_cut_at_max_episode_steps():
    c = Collector(counting_envs([99]), FixedActor(), seed=0, max_episode_steps=4)
    b = c.episodes()
    assert b.episode_lengths == [4] and b.truncated[3, 0]


def test_concat_envs_pads_invalid():
    c1 = Collector(counting_envs([2]), FixedActor(), seed=0).episodes()
    c2 = Collector(counting_envs([4]), FixedActor(), seed=0).episodes()
    b = concat_envs([c1, c2])
    assert b.rewards.shape == (4, 2) and b.obs.shape == (5, 2, 2)
    np.testing.assert_array_equal(b.valid[:, 0], [1, 1, 0, 0])
    assert b.episode_returns == [3.0, 10.0] and b.episode_end_steps == [2, 6]
    assert np.isfinite(b.obs).all()


def test_native_cartpole_autoreset_step_is_invalid_with_reward_zero():
    from rlfoundations.envs import make_env

    envs = make_env("CartPole-v1", 4)
    c = Collector(envs, FixedActor(), seed=0)  # always push left: episodes of ~10 steps
    b = c.steps(40)
    after_done = np.zeros_like(b.valid)
    after_done[1:] = (b.terminated | b.truncated)[:-1]
    assert after_done.any()
    np.testing.assert_array_equal(b.valid, ~after_done)
    assert (b.rewards[after_done] == 0).all() and (b.rewards[b.valid] == 1).all()
    # every finished episode's length counts only its valid steps
    assert b.episode_lengths and sum(b.episode_lengths) <= b.num_steps
    assert sum(b.episode_returns) == sum(b.episode_lengths)  # reward 1 per valid step


def test_episodes_cut_at_max_episode_steps_with_several_envs():
    c = Collector(counting_envs([99, 2, 99]), FixedActor(), seed=0, max_episode_steps=4)
    b = c.episodes()
    assert sorted(b.episode_lengths) == [2, 4, 4]
    assert b.truncated[3, 0] and b.truncated[3, 2] and b.terminated[1, 1]
