"""PendulumVectorEnv against Gymnasium's Pendulum-v1 driven by SyncVectorEnv, step for step."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.error import ResetNeeded
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from rlfoundations.envs.pendulum import PendulumVectorEnv

N = 4
SEED = 123


def reference(num_envs: int = N) -> gym.vector.SyncVectorEnv:
    """Gymnasium's own batch of Pendulum-v1 (TimeLimit 200), NEXT_STEP autoreset."""
    return gym.vector.SyncVectorEnv(
        [lambda: gym.make("Pendulum-v1")] * num_envs, autoreset_mode=AutoresetMode.NEXT_STEP
    )


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_matches_gymnasium_step_for_step_across_autoresets(dtype):
    ref, env = reference(), PendulumVectorEnv(N)
    obs_ref, _ = ref.reset(seed=SEED)
    obs, _ = env.reset(seed=SEED)
    # Same seeds give the same start states: RNG parity per env.
    np.testing.assert_array_equal(obs, obs_ref)
    np.testing.assert_array_equal(env.state, [e.unwrapped.state for e in ref.envs])

    rng = np.random.default_rng(0)
    n_truncated = 0
    for t in range(450):  # truncations at steps 200 and 401, autoresets at 201 and 402
        # Up to 2x the torque bound, so clipping inside step is exercised.
        actions = rng.uniform(-4.0, 4.0, size=(N, 1)).astype(dtype)
        obs_ref, rew_ref, term_ref, trunc_ref, _ = ref.step(actions)
        obs, rew, term, trunc, _ = env.step(actions)

        assert obs.dtype == np.float32 and obs.shape == (N, 3)
        assert rew.dtype == rew_ref.dtype == np.float64
        np.testing.assert_allclose(obs, obs_ref, rtol=1e-6, atol=1e-7, err_msg=f"step {t}")
        # Gymnasium squares numpy scalars through libm pow, one ulp off x * x now and then, so
        # the float32 torque term 0.001 u^2 may differ by ~1e-10; nothing else in r does.
        np.testing.assert_allclose(rew, rew_ref, rtol=1e-9, atol=1e-9, err_msg=f"step {t}")
        np.testing.assert_array_equal(term, term_ref)
        np.testing.assert_array_equal(trunc, trunc_ref)
        np.testing.assert_allclose(
            env.state, [e.unwrapped.state for e in ref.envs], rtol=1e-12, atol=1e-12
        )
        assert not term.any()
        n_truncated += int(trunc.all())
    assert n_truncated == 2
    assert (rew != 0).all()  # the last steps are ordinary steps, not resets


def test_autoreset_step_returns_reset_obs_and_zero_reward_and_ignores_action():
    envs = [PendulumVectorEnv(N), PendulumVectorEnv(N)]
    for env in envs:
        env.reset(seed=SEED)
    actions = np.zeros((N, 1), dtype=np.float32)
    for t in range(200):
        results = [env.step(actions) for env in envs]
        assert results[0][3].all() == (t == 199)
    # Reset observations, from each env's own Generator: a single Pendulum-v1's second reset.
    expected = []
    for i in range(N):
        single = gym.make("Pendulum-v1")
        single.reset(seed=SEED + i)
        expected.append(single.reset()[0])

    # Two copies, two different actions on the autoreset step: the action is ignored.
    other_actions = np.full((N, 1), 2.0, dtype=np.float32)
    out = [envs[0].step(actions), envs[1].step(other_actions)]
    for obs, rew, term, trunc, _ in out:
        np.testing.assert_array_equal(obs, np.stack(expected))
        np.testing.assert_array_equal(rew, np.zeros(N))
        assert not term.any() and not trunc.any()
    np.testing.assert_array_equal(envs[0].steps, np.zeros(N))
    # The new episode counts from here: 200 more steps to its truncation.
    for t in range(200):
        *_, trunc, _ = envs[0].step(actions)
        assert trunc.all() == (t == 199)


def test_reset_seeds_and_options_match_single_envs():
    env = PendulumVectorEnv(3)
    env.reset(seed=[5, 9, 11])
    for row, s in zip(env.state, [5, 9, 11], strict=True):
        single = gym.make("Pendulum-v1")
        single.reset(seed=s)
        np.testing.assert_array_equal(row, single.unwrapped.state)

    options = {"x_init": 0.5, "y_init": 0.25}
    obs, _ = env.reset(seed=SEED, options=options)
    for i in range(3):
        single = gym.make("Pendulum-v1")
        np.testing.assert_array_equal(obs[i], single.reset(seed=SEED + i, options=options)[0])
    assert np.all(np.abs(env.state) <= [0.5, 0.25])

    # seed=None keeps each env's Generator running, as Env.reset(seed=None) does.
    a = PendulumVectorEnv(2)
    a.reset(seed=1)
    second, _ = a.reset()
    single = gym.make("Pendulum-v1")
    single.reset(seed=1)
    np.testing.assert_array_equal(second[0], single.reset()[0])

    with pytest.raises(ValueError, match="num_envs=3"):
        env.reset(seed=[1, 2])


def test_spaces_and_shapes():
    env = PendulumVectorEnv(num_envs=5)
    single = gym.make("Pendulum-v1")
    assert env.num_envs == 5
    assert env.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert env.single_observation_space == single.observation_space
    assert env.single_action_space == single.action_space
    assert env.observation_space == batch_space(single.observation_space, 5)
    assert env.action_space == batch_space(single.action_space, 5)
    assert env.observation_space.shape == (5, 3) and env.action_space.shape == (5, 1)

    obs, info = env.reset(seed=0)
    assert info == {} and obs.shape == (5, 3) and obs.dtype == np.float32
    assert env.observation_space.contains(obs)
    obs, rew, term, trunc, info = env.step(env.action_space.sample())
    assert env.observation_space.contains(obs)
    assert rew.shape == term.shape == trunc.shape == (5,)
    assert rew.dtype == np.float64 and term.dtype == trunc.dtype == np.bool_
    assert env.state.shape == (5, 2) and env.state.dtype == np.float64

    with pytest.raises(ValueError, match=r"shape \(num_envs, 1\) = \(5, 1\)"):
        env.step(np.zeros(5, dtype=np.float32))
    env.close()
    assert env.closed


def test_errors():
    with pytest.raises(ValueError, match="render_mode must be None, got 'human'"):
        PendulumVectorEnv(2, render_mode="human")
    with pytest.raises(ValueError, match="num_envs must be a positive integer"):
        PendulumVectorEnv(0)
    with pytest.raises(ResetNeeded):
        PendulumVectorEnv(2).step(np.zeros((2, 1), dtype=np.float32))
