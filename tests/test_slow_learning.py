"""Longer learning tests: `make test-slow` (they are deselected from `make test`)."""

import numpy as np
import pytest

from rlfoundations import train

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("seed", range(5))
def test_ppo_cartpole_every_seed(seed):
    r = train("ppo", env="CartPole-v1", seed=seed, stop_when_solved=True, save=False, quiet=True)
    assert r["solved"], r


@pytest.mark.parametrize("seed", range(5))
def test_ppo_pendulum_every_seed(seed):
    r = train("ppo", env="Pendulum-v1", seed=seed, stop_when_solved=True, save=False,
              quiet=True)
    assert r["solved"] and r["final_eval_mean"] >= -200, r


@pytest.mark.parametrize("seed", range(3))
def test_a2c_cartpole_solves(seed):
    r = train("a2c", env="CartPole-v1", seed=seed, stop_when_solved=True, save=False,
              quiet=True)
    assert r["solved"], r


@pytest.mark.parametrize("baseline", ["none", "mean", "value"])
def test_reinforce_baselines_solve_cartpole(baseline):
    r = train("reinforce", env="CartPole-v1", seed=1, episodes=1500, baseline=baseline,
              eval_every=2000, stop_when_solved=True, save=False, quiet=True)
    assert r["solved"], r


def test_reinforce_pendulum_improves():
    """Exercise 3: the Gaussian policy learns on Pendulum-v1 (the initial policy scores
    about -1200); REINFORCE is slow here, so the bar is improvement, not solving."""
    r = train("reinforce", env="Pendulum-v1", seed=0, episodes=2000, num_envs=16,
              episodes_per_update=16, lr=1e-2, gamma=0.9, baseline="value", eval_every=0,
              save=False, quiet=True)
    assert r["final_eval_mean"] > -800, r


def test_a2c_pendulum_improves(tmp_path):
    """A2C learns Pendulum-v1 but does not hold it (its evaluations swing between about -650
    and -1600 over the 1M steps, see the README): the bar is the best evaluation and the
    second half of training against the first, not the final evaluation of one seed."""
    from rlfoundations.runs import read_progress

    train("a2c", env="Pendulum-v1", seed=0, quiet=True, run_dir=str(tmp_path / "a2c"))
    evals = [r["eval_mean"] for r in read_progress(tmp_path / "a2c", "eval")]
    half = len(evals) // 2
    assert max(evals) > -800, evals
    assert np.median(evals[half:]) > np.median(evals[:half]) + 100, evals


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_reinforce_inverted_pendulum_every_seed(seed):
    pytest.importorskip("mujoco")
    r = train("reinforce", env="InvertedPendulum-v5", seed=seed, stop_when_solved=True,
              save=False, quiet=True)
    assert r["solved"], r


@pytest.mark.parametrize("seed", range(2))
def test_sac_pendulum_solves_with_its_preset(seed):
    """Its preset (20k steps, lr 1e-3 as the Zoo's; 64-64, tau 0.02): -200 within 2k to 3k
    steps on seeds 0-4, where SB3 with the Zoo's settings ends near -150."""
    r = train("sac", env="Pendulum-v1", seed=seed, eval_every=2000, stop_when_solved=True,
              save=False, quiet=True)
    assert r["solved"] and r["final_eval_mean"] >= -200, r


def test_td3_pendulum_solves_with_its_preset():
    r = train("td3", env="Pendulum-v1", seed=0, eval_every=2000, stop_when_solved=True,
              save=False, quiet=True)
    assert r["solved"], r


@pytest.mark.parametrize("double_q", [False, True])
def test_dqn_cartpole_solves_with_its_preset(double_q):
    """The Zoo's earlier CartPole-v1 entry (50k steps): seeds 0-2 solved it at 17k to 32k."""
    r = train("dqn", env="CartPole-v1", seed=0, double_q=double_q, eval_every=2_000,
              target=475.0, stop_when_solved=True, save=False, quiet=True)
    assert r["solved"], r
