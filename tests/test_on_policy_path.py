"""The one on-policy path: the lesson's REINFORCE pinned, the fast paths against
their references, PPO's options by their behaviour, and the empty-batch guard."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch
from torch import nn

from rlfoundations import train
from rlfoundations.algos import ALGORITHMS, PPO, Algorithm
from rlfoundations.algos.ppo import clipped_value_loss
from rlfoundations.envs import make_env
from rlfoundations.nn import (
    CategoricalPolicy,
    GaussianPolicy,
    NumpyActor,
    TorchActor,
    UnsupportedPolicy,
    make_actor,
    orthogonal_init,
    value_for,
)
from rlfoundations.rollout import Batch, Collector
from rlfoundations.settings import PPOSettings
from rlfoundations.trainer import Trainer, settings_for

# The lesson's REINFORCE, seeds 0-4: env steps at solving, measured before the one-path
# change, per torch CPU capability. The float rounding of torch's CPU kernels differs
# between their AVX-512 and AVX2 builds, and a run is a chaotic function of it, so one
# machine kind cannot pin the other's runs; each is pinned exactly on its own kind.
LESSON_SOLVES_AT = {"AVX512": [16441, 16556, 20835, 16445, 29106],  # Intel Xeon, 2026-12-14
                    "AVX2": [36884, 16675, 20835, 20553, 20497]}   # AMD EPYC, 2026-12-17


# One seed in `make test` (the quickest to solve on both kinds), all five in `make test-slow`.
@pytest.mark.parametrize("seed", [pytest.param(seed, marks=() if seed == 1 else pytest.mark.slow)
                                  for seed in range(5)])
def test_lessons_reinforce_solves_at_the_same_env_steps_as_before_the_refactor(seed):
    """The lesson's settings (1 env, 1 episode per update), default evaluation every 4096
    steps: seeds 0-4 solve at exactly the pinned env steps of this CPU kind (any other
    kind: each solves within the lesson's budget)."""
    steps = train("reinforce", seed=seed, stop_when_solved=True, save=False,
                  quiet=True)["solved_at_env_steps"]
    pinned = LESSON_SOLVES_AT.get(torch.backends.cpu.get_cpu_capability())
    if pinned is not None:
        assert steps == pinned[seed]
    else:
        assert steps is not None


def test_every_algorithm_satisfies_the_protocol_and_declares_its_budget():
    space = gym.spaces.Box(-1, 1, (4,), np.float32)
    for name, cls in ALGORITHMS.items():
        box = name in ("sac", "td3")  # off-policy continuous control: a bounded Box
        small = {"buffer_size": 1000} if name in ("dqn", "sac", "td3") else {}
        s = settings_for(name, env="Pendulum-v1" if box else "CartPole-v1", **small)
        actions = gym.spaces.Box(-2, 2, (1,), np.float32) if box else gym.spaces.Discrete(2)
        agent = cls(s, space, actions, np.random.default_rng(0))
        assert isinstance(agent, Algorithm)
        unit, used, total = agent.budget()
        assert (unit, used) == (s.budget_unit, 0) and total == s.budget
        assert unit == ("episodes" if name == "reinforce" else "env_steps")
        loss = "q_loss" if name in ("dqn", "sac", "td3") else "loss"
        assert set(agent.metrics) >= {loss, "lr"}


# ------------------------------------------------------------------ actors
def _policies():
    obs, box = 5, gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    disc = gym.spaces.Discrete(3)
    yield "categorical relu", CategoricalPolicy(obs, 3), disc
    yield "categorical tanh", CategoricalPolicy(obs, 3, (16, 8), "tanh"), disc
    yield "gaussian relu", GaussianPolicy(obs, 2), box
    yield "gaussian tanh 64-64", GaussianPolicy(obs, 2, (64, 64), "tanh", -1.0), box
    yield "gaussian 256-256 zoo", GaussianPolicy(obs, 2, (256, 256), "relu", -2.0), box
    yield "no hidden layer", CategoricalPolicy(obs, 3, ()), disc


@pytest.mark.parametrize("name, policy, space", list(_policies()), ids=lambda x: str(x)[:24])
def test_numpy_actor_equals_the_torch_actor_on_every_policy_kind(name, policy, space):
    torch.manual_seed(0)
    orthogonal_init(policy)
    obs = np.random.default_rng(1).normal(size=(64, 5)).astype(np.float32)
    fast = NumpyActor(policy, np.random.default_rng(7), space)
    ref = TorchActor(policy, np.random.default_rng(7), space)
    np.testing.assert_allclose(fast.forward(obs), ref.forward(obs), rtol=1e-5, atol=1e-5)
    for deterministic in (False, True):
        for _ in range(3):
            a, env_a = fast.act(obs, deterministic)
            b, env_b = ref.act(obs, deterministic)
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
            np.testing.assert_allclose(env_a, env_b, rtol=1e-5, atol=1e-5)


class _WithLayerNorm(CategoricalPolicy):
    def __init__(self):
        super().__init__(4, 2)
        self.net = nn.Sequential(nn.Linear(4, 8), nn.LayerNorm(8), nn.ReLU(), nn.Linear(8, 2))


@pytest.mark.parametrize("policy", [
    _WithLayerNorm(),
    CategoricalPolicy(4, 2, (8,), "relu"),  # changed below to another activation
])
def test_numpy_actor_refuses_networks_it_does_not_implement(policy):
    if type(policy) is CategoricalPolicy:
        policy.net[1] = nn.ELU()
    with pytest.raises(UnsupportedPolicy):
        NumpyActor(policy, np.random.default_rng(0))
    actor = make_actor(policy, np.random.default_rng(0))
    assert isinstance(actor, TorchActor)  # the fallback acts as the policy does
    obs = np.random.default_rng(0).normal(size=(10, 4)).astype(np.float32)
    with torch.no_grad():
        want = policy(torch.from_numpy(obs)).argmax(-1).numpy()
    np.testing.assert_array_equal(actor.act(obs, deterministic=True)[0], want)


def test_orthogonal_init_gains():
    torch.manual_seed(0)
    policy = GaussianPolicy(6, 2, (64, 64))
    value = value_for(policy, 6, (64, 64), "relu", shared_trunk=False)
    orthogonal_init(policy, value)
    hidden = policy.mean_net[0].weight  # (64, 6): orthonormal columns scaled by sqrt 2
    np.testing.assert_allclose((hidden.T @ hidden).detach().numpy(), 2 * np.eye(6), atol=1e-5)
    head = policy.mean_net[-1].weight  # (2, 64): orthonormal rows scaled by 0.01
    np.testing.assert_allclose((head @ head.T).detach().numpy(), 1e-4 * np.eye(2), atol=1e-8)
    vhead = value.net[-1].weight  # (1, 64): unit norm
    assert float(vhead.detach().norm()) == pytest.approx(1.0, abs=1e-5)
    assert all(float(m.bias.detach().abs().max()) == 0 for m in policy.mean_net
               if isinstance(m, nn.Linear))


def test_ortho_init_setting_changes_the_initial_policy_only_when_on():
    def first_weight(**kw):
        s = settings_for("ppo", env="CartPole-v1", **kw)
        agent = PPO(s, gym.spaces.Box(-1, 1, (4,), np.float32), gym.spaces.Discrete(2),
                    np.random.default_rng(0))
        return agent.policy.net[-1].weight.detach().clone()

    torch.manual_seed(0)
    off = first_weight()
    torch.manual_seed(0)
    on = first_weight(ortho_init=True)
    assert float(off.abs().max()) > 0.05 and float(on.abs().max()) < 0.05  # gain 0.01


# ------------------------------------------------------------------ rollouts
@pytest.mark.parametrize("env_id", ["CartPole-v1", "Pendulum-v1"])
def test_one_env_fast_path_is_the_batched_episodes_path(env_id):
    """Collector._one_episode (one env, stepped directly) and the generic batched path give
    the same batch, the same random numbers and the same logged returns, to the bit."""
    batches = []
    for fast in (True, False):
        envs = make_env(env_id, 1)
        torch.manual_seed(3)
        policy = (CategoricalPolicy(4, 2) if env_id == "CartPole-v1" else GaussianPolicy(3, 1))
        actor = NumpyActor(policy, np.random.default_rng(5), envs.single_action_space)
        c = Collector(envs, actor, seed=11)
        batches.append([c._one_episode(False) if fast else c._batched_episodes(False)
                        for _ in range(3)])
    for a, b in zip(*batches, strict=True):
        assert a.episode_returns == b.episode_returns  # exactly, not approximately
        assert a.episode_lengths == b.episode_lengths
        for f in ("obs", "actions", "rewards", "terminated", "truncated", "valid"):
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)


@pytest.mark.parametrize(("env_id", "T"), [("CartPole-v1", 70), ("Pendulum-v1", 150),
                                           ("Hopper-v5", 64)])
def test_one_env_steps_fast_path_is_the_batched_steps_path(env_id, T):
    """Collector._one_env_steps and the generic _batched_steps: the same batches, episodes
    carried across calls, autoreset steps and logged returns, to the bit."""
    if env_id == "Hopper-v5":
        pytest.importorskip("mujoco")
    runs = []
    for fast in (True, False):
        envs = make_env(env_id, 1)
        torch.manual_seed(3)
        obs_dim, act = envs.single_observation_space.shape[0], envs.single_action_space
        policy = (CategoricalPolicy(obs_dim, 2) if env_id == "CartPole-v1"
                  else GaussianPolicy(obs_dim, act.shape[0], log_std_init=0.5))
        actor = NumpyActor(policy, np.random.default_rng(5), act)
        c = Collector(envs, actor, seed=11)
        runs.append([c._one_env_steps(T) if fast else c._batched_steps(T) for _ in range(6)])
        runs[-1].append((c._after_done.copy(), c._ep_return.copy(), c._ep_length.copy()))
    *fast, state_a = runs[0]
    *ref, state_b = runs[1]
    for x, y in zip(state_a, state_b, strict=True):
        np.testing.assert_array_equal(x, y)
    ended = 0
    for a, b in zip(fast, ref, strict=True):
        assert a.episode_returns == b.episode_returns  # exactly, not approximately
        assert a.episode_lengths == b.episode_lengths
        assert a.episode_end_steps == b.episode_end_steps
        ended += len(a.episode_returns)
        for f in ("obs", "actions", "rewards", "terminated", "truncated", "valid"):
            x, y = getattr(a, f), getattr(b, f)
            assert x.dtype == y.dtype, f
            np.testing.assert_array_equal(x, y, err_msg=f)
    assert ended >= 2 and not all(a.valid.all() for a in fast)  # episodes ended and autoreset


# ------------------------------------------------------------------ PPO behaviour
def _ppo(**kw) -> tuple[PPO, Batch]:
    s = dataclasses.replace(settings_for("ppo", env="CartPole-v1", preset="none"),
                            **{"num_envs": 4, "n_steps": 64, "batch_size": 64, "n_epochs": 10,
                               **kw})
    envs = make_env("CartPole-v1", s.num_envs)
    torch.manual_seed(0)
    agent = PPO(s, envs.single_observation_space, envs.single_action_space,
                np.random.default_rng(0))
    return agent, agent.collect(Collector(envs, agent.actor, seed=0))


def test_target_kl_stops_the_epochs_early():
    full = _ppo()[0].update(_ppo()[1])
    assert full["epochs_run"] == pytest.approx(10.0)
    agent, batch = _ppo(target_kl=1e-9, lr=1e-2)
    tiny = agent.update(batch)
    # the first minibatch step moves the policy, the second measures a KL > 1.5e-9 and stops
    assert tiny["epochs_run"] == pytest.approx(2 / 4)


def test_clipped_value_loss_against_a_hand_computed_one():
    """V = (1, 2), V_old = (0.5, 2.1), R = (0, 3), clip 0.2: V clipped to (0.7, 2.0), so
    L = ((0.7 - 0)^2 + (2 - 3)^2) / 2 = 0.745 (unclipped: 1.0); the clipped V gets no
    gradient."""
    v = torch.tensor([1.0, 2.0], requires_grad=True)
    old, R = torch.tensor([0.5, 2.1]), torch.tensor([0.0, 3.0])
    loss = clipped_value_loss(v, old, R, 0.2)
    assert float(loss) == pytest.approx(0.745)
    loss.backward()
    np.testing.assert_allclose(v.grad.numpy(), [0.0, -1.0])  # d/dV2 of (V2 - 3)^2 / 2
    assert float(clipped_value_loss(v, old, R, None)) == pytest.approx(1.0)


def test_ppo_value_clipping_holds_the_value_loss_at_its_start():
    """With clip_range_vf = 1e-8, V stays at V_old inside the loss: the value loss averaged
    over 10 epochs is the loss at V_old; without clipping the critic learns and it falls."""
    from rlfoundations.algos.base import values_of

    losses = {}
    for clip in (1e-8, None):
        agent, batch = _ppo(clip_range_vf=clip, lr=3e-3)
        _, returns, _ = agent.advantages(batch, agent.s.gae_lambda)
        v_old = values_of(agent.value, batch.obs)[:-1]
        start = float(np.mean((v_old[batch.valid] - returns[batch.valid]) ** 2))
        losses[clip] = (agent.update(batch)["value_loss"], start)
    clipped, start = losses[1e-8]
    assert clipped == pytest.approx(start, rel=1e-4)
    free, start = losses[None]
    assert free < 0.8 * start


def test_lr_and_clip_anneal_linearly_over_the_budget():
    s = dataclasses.replace(settings_for("ppo", env="CartPole-v1", preset="none"),
                            num_envs=4, n_steps=25, batch_size=100, n_epochs=1,
                            total_timesteps=400, lr=1e-3, clip_range=0.2, anneal_lr=True,
                            anneal_clip=True)
    trainer = Trainer(dataclasses.replace(s, save=False, quiet=True, eval_every=0,
                                          eval_episodes=1))
    trainer.run()
    rows = [r for r in trainer.log.rows if r["kind"] == "update"]
    # each update learns from 100 steps (autoreset steps excluded, so a little fewer):
    # lr = 1e-3 (1 - steps before the batch / 400)
    steps_before = [0] + [r["env_steps"] for r in rows[:-1]]
    for r, before in zip(rows, steps_before, strict=True):
        assert r["lr"] == pytest.approx(1e-3 * (1 - before / 400))
        assert r["clip_range"] == pytest.approx(0.2 * (1 - before / 400))
    assert rows[0]["lr"] == pytest.approx(1e-3)  # start
    assert 0 < rows[-1]["lr"] < 0.4e-3  # near the end
    group_lrs = {g["lr"] for g in trainer.agent.optimizer.param_groups}
    assert group_lrs == {rows[-1]["lr"]}  # both networks' learning rates follow


# ------------------------------------------------------------------ the empty-batch guard
def test_batch_of_only_autoreset_steps_is_not_learned_from():
    """n_steps 1 on one env: after each episode's end the next rollout holds only the
    autoreset step (no valid transition). The trainer must not call update on it."""
    s = dataclasses.replace(settings_for("a2c", env="CartPole-v1"), num_envs=1, n_steps=1,
                            total_timesteps=300, eval_every=0, eval_episodes=2, save=False,
                            quiet=True)
    trainer = Trainer(s)
    seen = []
    real_update = trainer.agent.update
    trainer.agent.update = lambda batch: seen.append(batch.num_steps) or real_update(batch)
    summary = trainer.run()
    assert summary["episodes"] >= 5  # so there were autoreset-only batches
    assert seen and min(seen) == 1  # never called on an empty batch
    updates = [r for r in trainer.log.rows if r["kind"] == "update"]
    assert len(updates) == summary["env_steps"] and all(np.isfinite(r["loss"]) for r in updates)


# ------------------------------------------------------------------ settings, torch-free
def test_settings_and_the_tabular_cli_never_import_torch():
    code = ("import sys; from rlfoundations.cli import main; "
            "import rlfoundations.settings; "
            "rc = main(['mdp', 'solve', 'gridworld']); main(['--help']); "
            "main(['train', '--help']); "
            "assert 'torch' not in sys.modules, 'torch imported'; sys.exit(rc)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "reinforce" in r.stdout and "ppo" in r.stdout  # rlf train --help lists them


def test_settings_object_trains_directly():
    s = dataclasses.replace(PPOSettings(env="CartPole-v1"), total_timesteps=1024, save=False,
                            quiet=True, eval_episodes=2)
    assert train(s)["env_steps"] >= 1024
    with pytest.raises(ValueError, match="'lr': input should be greater than 0"):
        train(dataclasses.replace(s, lr=-1.0))
