"""The lean MuJoCo steps (rlfoundations.envs.lean) against Gymnasium's own, bit for bit."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

pytest.importorskip("mujoco")

import gymnasium as gym  # noqa: E402

from rlfoundations.envs import make_env  # noqa: E402
from rlfoundations.envs.lean import LEAN, LeanHopper, lean_spec  # noqa: E402

UPRIGHT = {"terminate_when_unhealthy": False, "healthy_z_range": (0.9, 1.5),
           "healthy_angle_range": (-0.1, 0.1), "healthy_reward": 0.5}
"""Non-default settings for Hopper and Walker2d; the narrow ranges end episodes often."""
CASES = [
    ("Hopper-v5", {}),
    ("Hopper-v5", {**UPRIGHT, "healthy_state_range": (-3.0, 3.0),
                   "exclude_current_positions_from_observation": False}),
    ("Hopper-v5", {"healthy_state_range": (-1.0, 1.0), "ctrl_cost_weight": 0.1}),
    ("Walker2d-v5", {}),
    ("Walker2d-v5", {**UPRIGHT, "forward_reward_weight": 2.0, "ctrl_cost_weight": 0.1}),
]


def same_step(a, b) -> None:
    (o1, r1, te1, tr1, i1), (o2, r2, te2, tr2, i2) = a, b
    assert o1.dtype == o2.dtype and o1.shape == o2.shape
    np.testing.assert_array_equal(o1, o2, strict=True)
    assert (r1, te1, tr1) == (r2, te2, tr2)
    assert i1.keys() == i2.keys() and all(i1[k] == i2[k] for k in i1)


@pytest.mark.parametrize(("env_id", "kwargs"), CASES)
def test_lean_step_is_gymnasiums_bit_for_bit(env_id, kwargs):
    ref = gym.make(env_id, **kwargs)
    lean = gym.make(lean_spec(gym.spec(env_id)), **kwargs)
    assert type(lean.unwrapped) is LEAN[env_id][1] and lean.unwrapped.lean
    rng = np.random.default_rng(0)
    o1, _ = ref.reset(seed=7)
    o2, _ = lean.reset(seed=7)
    np.testing.assert_array_equal(o1, o2)
    unhealthy = 0
    for t in range(1500):
        # float32 and float64 actions, some beyond the bounds (the env gets them unclipped)
        a = rng.normal(0, 1.5, ref.action_space.shape).astype(np.float32 if t % 2 else float)
        out = ref.step(a)
        same_step(out, lean.step(a))
        unhealthy += out[4].get("reward_survive", 1.0) == 0
        if out[2] or out[3]:
            o1, _ = ref.reset()
            o2, _ = lean.reset()
            np.testing.assert_array_equal(o1, o2)
    assert unhealthy >= 5  # the health check said no, ending an episode or not
    ref.close()
    lean.close()


@pytest.mark.parametrize("env_id", ["Hopper-v5", "Walker2d-v5"])
def test_health_check_agrees_on_states_at_and_beyond_the_limits(env_id):
    """Random states around the limits, exact limit values, NaN and inf: the lean check
    answers as Gymnasium's ``is_healthy``."""
    env = gym.make(lean_spec(gym.spec(env_id))).unwrapped
    env.reset(seed=0)
    rng = np.random.default_rng(1)
    edges = np.array([0.8, 2.0, -1.0, 1.0, -100.0, 100.0, 0.7, np.nan, np.inf, -np.inf])
    healthy = 0
    for _ in range(3000):
        qpos = rng.normal(0, 0.6, env.model.nq) + np.array([0, 1.25] + [0] * (env.model.nq - 2))
        qvel = rng.normal(0, 40, env.model.nv)
        for x in (qpos, qvel):
            hit = rng.random(x.size) < 0.05
            x[hit] = rng.choice(edges, hit.sum())
        env.data.qpos[:], env.data.qvel[:] = qpos, qvel
        assert env._healthy() == env.is_healthy
        healthy += env.is_healthy
    assert 300 < healthy < 2700  # both answers were exercised


def test_a_renamed_gymnasium_setting_falls_back_to_gymnasiums_step(monkeypatch):
    monkeypatch.setattr(LeanHopper, "SETTINGS", (*LeanHopper.SETTINGS, "_renamed_in_1_9"))

    def broken(self):
        raise AssertionError("the lean step ran")

    monkeypatch.setattr(LeanHopper, "_healthy", broken)
    ref, lean = gym.make("Hopper-v5"), gym.make(lean_spec(gym.spec("Hopper-v5")))
    assert lean.unwrapped.lean is False
    ref.reset(seed=3)
    lean.reset(seed=3)
    for _ in range(50):
        a = ref.action_space.sample()
        same_step(ref.step(a), lean.step(a))


def test_lean_spec_only_replaces_the_gymnasium_classes_it_was_written_for():
    assert lean_spec(gym.spec("HalfCheetah-v5")) is None
    assert lean_spec(gym.spec("Ant-v5")) is None
    assert lean_spec(gym.spec("Pendulum-v1")) is None
    moved = dataclasses.replace(gym.spec("Hopper-v5"), entry_point="somewhere:Else")
    assert lean_spec(moved) is None
    spec = lean_spec(gym.spec("Hopper-v5"))
    assert spec.id == "Hopper-v5" and spec.max_episode_steps == 1000


def test_make_env_steps_the_lean_envs_unless_told_not_to():
    for env_id, (parent, lean) in LEAN.items():
        assert type(make_env(env_id, 2).envs[1].unwrapped) is lean
        assert type(make_env(env_id, 1, lean=False).envs[0].unwrapped) is parent
    envs = make_env("Hopper-v5", 1)
    assert envs.envs[0].spec.max_episode_steps == 1000  # the TimeLimit is Gymnasium's


def test_the_lean_env_setting_reaches_training_and_evaluation():
    from gymnasium.envs.mujoco.hopper_v5 import HopperEnv

    from rlfoundations.trainer import Trainer, settings_for

    for lean, cls in ((True, LeanHopper), (False, HopperEnv)):
        t = Trainer(settings_for("ppo", env="Hopper-v5", lean_env=lean, save=False, quiet=True,
                                 eval_episodes=2))
        assert type(t.envs.envs[0].unwrapped) is cls
        assert type(t.evaluator.envs.envs[0].unwrapped) is cls
        t.envs.close()
        t.evaluator.close()
