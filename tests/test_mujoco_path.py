"""Robot control on the one path: MuJoCo presets run; observation
normalization is frozen at evaluation, saved with the model and used wherever the policy
acts; reward scaling leaves logged returns raw."""

from __future__ import annotations

import numpy as np
import pytest

from rlfoundations import train
from rlfoundations.algos import ppo_fast
from rlfoundations.algos.ppo import PPO
from rlfoundations.cli import main
from rlfoundations.envs import make_env
from rlfoundations.evaluate import Evaluator, load_policy, record_gif
from rlfoundations.runs import read_progress
from rlfoundations.trainer import resume, settings_for

pytest.importorskip("mujoco")


def test_hopper_trains_from_its_preset_and_the_normalizer_travels_with_the_model(tmp_path):
    run = tmp_path / "hopper"
    s = settings_for("ppo", env="Hopper-v5")
    assert (s.normalize_obs, s.normalize_reward, s.hidden, s.n_steps) == (
        True, True, (64, 64), 2048)
    summary = train("ppo", env="Hopper-v5", total_timesteps=1024, n_steps=512,
                    run_dir=str(run), quiet=True, eval_episodes=2)
    assert summary["env_steps"] >= 1024
    policy, _ = load_policy(run)
    norm = policy.obs_normalizer
    assert norm is not None and norm.frozen and norm.rms.count > 1000
    count, mean = norm.rms.count, norm.rms.mean.copy()
    with_norm = Evaluator(policy, "Hopper-v5", 2, seed=5)()
    assert norm.rms.count == count and np.array_equal(norm.rms.mean, mean)  # frozen
    policy.obs_normalizer = None
    without = Evaluator(policy, "Hopper-v5", 2, seed=5)()
    assert not np.allclose(with_norm, without)  # it was applied


def test_reward_scaling_leaves_the_logged_returns_raw(tmp_path):
    """The first rollout is collected before any update, so with and without reward scaling
    its episodes must log the same returns: what is scaled is only what learning sees."""
    first = {}
    for scaled in (False, True):
        run = tmp_path / f"scaled{scaled}"
        train("ppo", env="Pendulum-v1", preset="none", num_envs=4, n_steps=256,
              batch_size=256, total_timesteps=2048, run_dir=str(run), quiet=True,
              eval_episodes=2, normalize_reward=scaled)
        updates = read_progress(run, "update")
        first[scaled] = [r["return"] for r in read_progress(run, "episode")
                         if r["env_steps"] <= updates[0]["env_steps"]]
        later = [r["return"] for r in read_progress(run, "episode")]
        assert min(later) < -500  # Pendulum's raw scale (scaled rewards are ~1 a step)
    assert len(first[True]) >= 4 and first[True] == first[False]


def test_normalizer_statistics_are_checkpointed_and_resumed(tmp_path):
    run = tmp_path / "pend"
    train("ppo", env="Pendulum-v1", total_timesteps=2048, run_dir=str(run), quiet=True,
          eval_episodes=2, normalize_obs=True, normalize_reward=True)
    before = load_policy(run)[0].obs_normalizer.rms.count
    resume(run, quiet=True)  # finished: nothing to do, statistics unchanged
    assert load_policy(run)[0].obs_normalizer.rms.count == before


def test_eval_and_gif_of_a_normalized_mujoco_run(tmp_path, capsys):
    run = tmp_path / "ip"
    assert main(["train", "ppo", "--env", "InvertedPendulum-v5", "--total-timesteps", "256",
                 "--run-dir", str(run), "--quiet", "--eval-episodes", "2"]) == 0
    capsys.readouterr()
    gif = tmp_path / "ip.gif"
    assert main(["eval", str(run), "--episodes", "2", "--gif", str(gif)]) == 0
    assert gif.read_bytes()[:6] == b"GIF89a"
    policy, _ = load_policy(run)
    gif = record_gif(policy, "InvertedPendulum-v5", tmp_path / "b.gif", max_frames=20)
    assert gif.episode_return > 0


def test_lessons_gaussian_reinforce_solves_inverted_pendulum_from_its_preset():
    """Exercise 3 on a robot: the Gaussian REINFORCE (value baseline, normalized
    observations; presets/reinforce.json) reaches a 10-episode evaluation of 950 (the
    maximum is 1000). Seed 0 solves at 11.6k env steps; the budget is its 6000 episodes."""
    r = train("reinforce", env="InvertedPendulum-v5", seed=0, stop_when_solved=True,
              save=False, quiet=True)
    assert r["solved"] and r["final_eval_mean"] >= 950, r


def test_ppo_solves_inverted_pendulum_with_no_flags_on_the_fast_path():
    """The built-in preset (4 envs x 64 steps, minibatch 64, 64-64 tanh, normalized
    observations and rewards) reaches a 10-episode evaluation of 950 within 12k env steps
    on seed 0 (it solves at about 4k; benchmarks/mujoco.py times it), on the fast path."""
    s = settings_for("ppo", env="InvertedPendulum-v5")
    envs = make_env(s.env, s.num_envs)
    agent = PPO(s, envs.single_observation_space, envs.single_action_space,
                np.random.default_rng(0))
    assert isinstance(agent.fast, ppo_fast.StackedActorCritic)
    r = train("ppo", env="InvertedPendulum-v5", seed=0, stop_when_solved=True, save=False,
              quiet=True, total_timesteps=12_000)
    assert r["solved"] and r["final_eval_mean"] >= 950, r
