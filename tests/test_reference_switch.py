"""The one switch (``rlfoundations.reference``): under ``reference_paths()`` (or
``RLF_REFERENCE=1``) every fast path takes its reference, and short learning runs give the
same results both ways on the same seeds.

What "the same" means, per twin (the table in ``rlfoundations.reference``):

* bit for bit, where the fast path promises it: the lean MuJoCo step and the one-env
  collectors. The runs of ``EXACT`` force the reference
  paths with the twins that do not promise it held on their fast side, and compare hashes
  of every parameter and every logged metric.
* to a stated tolerance, where it does not: the numpy actor (float32 matrix products summed
  in another order than torch's), the Pendulum vector env (rewards off by an ulp), the
  sweep kernel (init added first, not last), the fast PPO update. The runs of ``CLOSE``
  force every reference path.
"""

from __future__ import annotations

import hashlib
import json
import os

import numpy as np
import pytest
import scipy.sparse as sp
import torch

from rlfoundations import envs, nn, reference, rollout
from rlfoundations.envs.pendulum import PendulumVectorEnv
from rlfoundations.envs.serial import SerialVectorEnv
from rlfoundations.mdp import TabularMDP, policy_evaluation, value_iteration
from rlfoundations.mdp import kernel as kernel_module
from rlfoundations.mdp.kernel import SweepOperator
from rlfoundations.nn import CategoricalPolicy, NumpyActor, TorchActor, make_actor
from rlfoundations.reference import reference_paths
from rlfoundations.trainer import Trainer, settings_for


@pytest.fixture(autouse=True)
def _fast_outside_the_blocks(monkeypatch):
    """The fast paths outside ``reference_paths()`` blocks, even if the suite itself runs
    with RLF_REFERENCE=1."""
    monkeypatch.setenv(reference.ENV_VAR, "0")


def _refuse(*args, **kwargs):
    raise AssertionError("a fast path ran under reference_paths()")


# ------------------------------------------------------------------ the switch
def test_reference_paths_sets_the_variable_for_the_block_and_restores_it(monkeypatch):
    monkeypatch.delenv(reference.ENV_VAR, raising=False)
    assert not reference.forced()
    with reference_paths():
        assert reference.forced() and os.environ[reference.ENV_VAR] == "1"
        with reference_paths(False):
            assert not reference.forced()
        assert reference.forced()
        assert reference.summary()["reference"] is True
    assert reference.ENV_VAR not in os.environ
    monkeypatch.setenv(reference.ENV_VAR, "0")
    assert not reference.forced()


# ------------------------------------------- each fast path takes its reference
def test_lean_mujoco_step_gives_way_to_gymnasiums():
    pytest.importorskip("mujoco")
    from gymnasium.envs.mujoco.hopper_v5 import HopperEnv

    from rlfoundations.envs.lean import LeanHopper

    fast = envs.make_env("Hopper-v5")
    assert type(fast.envs[0].unwrapped) is LeanHopper
    with reference_paths():
        ref = envs.make_env("Hopper-v5")
    assert type(ref.envs[0].unwrapped) is HopperEnv
    fast.close()
    ref.close()


def test_pendulum_vector_env_gives_way_to_the_serial_loop():
    assert isinstance(envs.make_env("Pendulum-v1", 4), PendulumVectorEnv)
    with reference_paths():
        for native in (None, True):
            ref = envs.make_env("Pendulum-v1", 4, native=native)
            assert isinstance(ref, SerialVectorEnv) and ref.num_envs == 4


def _collector(policy_env: str = "CartPole-v1", seed: int = 3) -> rollout.Collector:
    env = envs.make_env(policy_env, 1)
    policy = CategoricalPolicy(4, 2)
    return rollout.Collector(env, make_actor(policy, np.random.default_rng(0),
                                             env.single_action_space), seed=seed)


@pytest.mark.parametrize("fast, call", [("_one_env_steps", lambda c: c.steps(40)),
                                        ("_one_episode", lambda c: c.episodes())])
def test_one_env_collectors_give_way_to_the_batched_ones(monkeypatch, fast, call):
    torch.manual_seed(0)
    expected = call(_collector())
    monkeypatch.setattr(rollout.Collector, fast, _refuse)
    torch.manual_seed(0)
    with reference_paths():
        got = call(_collector())
    for name in ("obs", "actions", "rewards", "terminated", "truncated", "valid"):
        np.testing.assert_array_equal(getattr(got, name), getattr(expected, name))
    assert got.episode_returns == expected.episode_returns


def test_numpy_actor_gives_way_to_the_torch_actor():
    policy = CategoricalPolicy(4, 2)
    assert type(make_actor(policy, np.random.default_rng(0))) is NumpyActor
    with reference_paths():
        assert type(make_actor(policy, np.random.default_rng(0))) is TorchActor


def test_sweep_kernel_gives_way_to_the_scipy_product(monkeypatch):
    rng = np.random.default_rng(0)
    P = sp.random(600, 150, density=0.05, random_state=1, format="csr")
    x, init = rng.standard_normal(150), rng.standard_normal(600)
    op = SweepOperator(P, threads=3, block_bytes=8 * 16, blocked=True)
    fast = op.matvec(x, init=init)
    monkeypatch.setattr(kernel_module, "_csr_matvec", _refuse)
    with reference_paths():
        out = np.empty(600)
        got = op.matvec(x, out, init)
    assert got is out
    np.testing.assert_array_equal(got, P @ x + init)  # the reference is the scipy product
    np.testing.assert_allclose(got, fast, rtol=1e-13, atol=1e-13)  # to rounding only


# ---------------------------------------------------- learning runs, both ways
def _run(algo: str, env: str, **settings) -> tuple[dict, list, dict]:
    trainer = Trainer(settings_for(algo, env=env, save=False, quiet=True, eval_every=0,
                                   eval_episodes=1, seed=0, torch_threads=1, **settings))
    summary = trainer.run()
    params = {f"{name}.{key}": value.detach().clone()
              for name, module in sorted(trainer.agent.modules().items())
              for key, value in sorted(module.state_dict().items())}
    rows = [{k: v for k, v in r.items() if k != "wall_s"} for r in trainer.log.rows]
    return params, rows, summary


def _hash(params: dict, rows: list) -> str:
    h = hashlib.sha256()
    for key, value in params.items():
        h.update(key.encode())
        h.update(value.contiguous().numpy().tobytes())
    h.update(json.dumps(rows, sort_keys=True, default=str).encode())
    return h.hexdigest()


HOPPER = {"n_steps": 256, "batch_size": 64, "n_epochs": 2, "total_timesteps": 2 * 256}
EXACT = [  # (algo, env, settings, the twins held fast: they do not promise bit for bit)
    ("reinforce", "CartPole-v1", {"episodes": 40}, [nn]),
    ("a2c", "CartPole-v1", {"total_timesteps": 3 * 8 * 5}, [nn]),
    ("ppo", "CartPole-v1", {"total_timesteps": 2 * 1024}, [nn]),
    ("ppo", "Pendulum-v1", {"total_timesteps": 2 * 1024, "fast_update": False}, [nn, envs]),
    ("ppo", "Hopper-v5", {**HOPPER, "fast_update": False}, [nn]),
]


@pytest.mark.parametrize("algo, env, settings, held", EXACT,
                         ids=[f"{a}-{e}" for a, e, *_ in EXACT])
def test_learning_runs_agree_bit_for_bit_on_the_exact_twins(monkeypatch, algo, env, settings,
                                                           held):
    """Every parameter and logged metric equal: the reference paths that promise the same
    floats (the lean env, the one-env collectors) give them."""
    if env == "Hopper-v5":
        pytest.importorskip("mujoco")
    fast = _run(algo, env, **settings)
    with monkeypatch.context() as m, reference_paths():
        for module in held:
            m.setattr(module, "forced", lambda: False)
        ref = _run(algo, env, **settings)
    assert _hash(*ref[:2]) == _hash(*fast[:2])


CLOSE = [  # (algo, env, settings): every reference path, the PPO update's included
    ("reinforce", "CartPole-v1", {"episodes": 40}),
    ("ppo", "Pendulum-v1", {"total_timesteps": 1024}),
    ("ppo", "Hopper-v5", HOPPER),
]
RETURNS_RTOL = 1e-5
"""Logged episode returns: the Pendulum env's rewards differ by an ulp and the actors' means
by float32 rounding, so the returns move by about 1e-7 relative here (one Pendulum update:
after it, the parameters' differences move the next returns by about 1e-3)."""
PARAMS_ATOL = 1e-3
"""Parameters after the updates: rounding differences in the actions grow through the
updates (about 1e-4 after one Pendulum update)."""


@pytest.mark.parametrize("algo, env, settings", CLOSE, ids=[f"{a}-{e}" for a, e, _ in CLOSE])
def test_learning_runs_agree_to_a_tolerance_on_every_reference_path(algo, env, settings):
    if env == "Hopper-v5":
        pytest.importorskip("mujoco")
    fast = _run(algo, env, **settings)
    with reference_paths():
        ref = _run(algo, env, **settings)
    for key, value in fast[0].items():
        torch.testing.assert_close(ref[0][key], value, rtol=0.0, atol=PARAMS_ATOL)
    returns = [[r["return"] for r in rows if "return" in r] for rows in (fast[1], ref[1])]
    assert len(returns[0]) == len(returns[1]) > 0
    np.testing.assert_allclose(returns[1], returns[0], rtol=RETURNS_RTOL)


def test_a_tabular_solve_agrees_through_the_kernel_and_its_reference():
    """Value iteration and iterative evaluation on a random MDP: V to 1e-10, the same
    greedy policy, the same number of sweeps (the kernel rounds, it does not approximate)."""
    rng = np.random.default_rng(0)
    S, A, K = 400, 3, 5  # K successors per (s, a)
    n = S * A
    cols = np.sort(rng.integers(0, S, size=(n, K)), axis=1)
    probs = rng.random((n, K))
    probs /= probs.sum(axis=1, keepdims=True)
    P = sp.csr_matrix((probs.ravel(), cols.ravel(), np.arange(0, n * K + 1, K)), shape=(n, S))
    mdp = TabularMDP(P, rng.random((S, A)), 0.95)
    uniform = np.full((S, A), 1.0 / A)
    fast = [value_iteration(mdp, tol=1e-9), policy_evaluation(mdp, uniform, method="iterative")]
    with reference_paths():
        ref = [value_iteration(mdp, tol=1e-9),
               policy_evaluation(mdp, uniform, method="iterative")]
    for f, r in zip(fast, ref, strict=True):
        np.testing.assert_allclose(r.V, f.V, rtol=0.0, atol=1e-10)
        np.testing.assert_array_equal(r.policy, f.policy)
        assert r.iterations == f.iterations
