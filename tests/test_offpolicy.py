"""The off-policy path: DQN, SAC and TD3 on the shared trainer, their fast updates against
the autograd reference, their actors in numpy against torch, resume with the buffer."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from rlfoundations import reference, train
from rlfoundations.algos import DQN, SAC, TD3, offpolicy_fast
from rlfoundations.checkpoint import CHECKPOINT_FILE, load
from rlfoundations.cli import main
from rlfoundations.evaluate import load_policy
from rlfoundations.qnets import (
    DeterministicPolicy,
    EpsilonGreedyActor,
    NoisyActor,
    SquashedActor,
    SquashedGaussianPolicy,
    TwinQ,
)
from rlfoundations.runs import read_progress
from rlfoundations.settings import builtin_presets
from rlfoundations.trainer import Trainer, resume, settings_for

# (obs_dim, act_dim) of every env with an off-policy preset (no MuJoCo needed to build them)
SHAPES = {"Pendulum-v1": (3, 1), "InvertedPendulum-v5": (4, 1),
          "InvertedDoublePendulum-v5": (9, 1), "Hopper-v5": (11, 3), "HalfCheetah-v5": (17, 6),
          "Walker2d-v5": (17, 6), "Ant-v5": (105, 8), "Swimmer-v5": (8, 2)}


def spaces(obs_dim: int, act_dim: int):
    return (gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32),
            gym.spaces.Box(-2.0, 2.0, (act_dim,), np.float32))


def filled(agent, rng: np.random.Generator, n: int = 512):
    """The agent's buffer filled with n random transitions."""
    buf = agent.buffer
    buf.obs[:n] = rng.standard_normal(buf.obs[:n].shape)
    buf.next_obs[:n] = rng.standard_normal(buf.obs[:n].shape)
    buf.actions[:n] = rng.uniform(-1, 1, buf.actions[:n].shape)
    buf.rewards[:n] = rng.standard_normal(n)
    buf.terminated[:n] = rng.random(n) < 0.1
    buf.discounts[:n] = 0.99
    buf.size = buf.pos = n
    return agent


def agent_for(cls, env: str, fast: bool, **settings):
    obs_dim, act_dim = SHAPES[env]
    preset = builtin_presets(cls.name).get(env, {})
    s = cls.settings_type(env=env, fast_update=fast, buffer_size=1024,
                          hidden=tuple(preset["hidden"]) if "hidden" in preset else None,
                          **settings)
    return cls(s, *spaces(obs_dim, act_dim), np.random.default_rng(0))


def test_twin_q_batched_is_the_critics_one_by_one():
    torch.manual_seed(0)
    q = TwinQ(5, 2, (32, 16))
    obs, act = torch.randn(64, 5), torch.randn(64, 2)
    fast, ref = q(obs, act), q.forward_reference(obs, act)
    assert fast.shape == (2, 64)
    torch.testing.assert_close(fast, ref, rtol=1e-5, atol=1e-6)
    g_fast = torch.autograd.grad(fast.sum(), list(q.parameters()))
    g_ref = torch.autograd.grad(ref.sum(), list(q.parameters()))
    for a, b in zip(g_fast, g_ref, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    a = act.clone().requires_grad_()
    assert all(p.grad is None for p in q.parameters())
    q(obs, a, detach_params=True).sum().backward()  # dQ/da only: no parameter gradient
    assert a.grad is not None and all(p.grad is None for p in q.parameters())


def steps(agent, n: int) -> dict[str, float]:
    """n gradient steps, as the off-policy path takes them; the metrics update() reports."""
    for _ in range(n):
        agent._add(agent.learn_step(agent.sample()))
        agent.grad_steps += 1
    return agent.update(None)


def learned_state(agent) -> dict[str, torch.Tensor]:
    """What a checkpoint holds of the learning: networks, targets, Adam's moments and steps."""
    tensors, _ = agent.state_for_checkpoint()
    return {k: v for k, v in tensors.items() if not k.startswith("replay.")}


def assert_same_learning(fast: dict, ref: dict) -> None:
    assert fast.keys() == ref.keys()
    for key in fast:
        torch.testing.assert_close(fast[key], ref[key], rtol=1e-4, atol=2e-5,
                                   msg=lambda m, key=key: f"{key}: {m}")


@pytest.mark.parametrize("cls", [SAC, TD3])
@pytest.mark.parametrize("env", list(SHAPES))
def test_fast_update_takes_the_reference_steps(cls, env):
    """Three gradient steps from the same networks, minibatches and torch RNG (TD3: the
    second with the actor's step): the hand-written step and the autograd reference report the
    same metrics and end at the same parameters, targets and Adam moments (to float32
    rounding), on the preset's network shape."""
    ends, metrics = [], []
    for fast in (True, False):
        torch.manual_seed(0)  # the same initial networks
        agent = filled(agent_for(cls, env, fast), np.random.default_rng(1))
        assert agent.fast() is fast
        torch.manual_seed(3)
        metrics.append(steps(agent, 3))
        ends.append(learned_state(agent))
    assert set(metrics[0]) == set(metrics[1]) >= {"q_loss", "actor_loss", "q_mean"}
    for key, value in metrics[1].items():
        assert metrics[0][key] == pytest.approx(value, rel=1e-4, abs=1e-5), key
    assert_same_learning(*ends)


# (obs_dim, n_actions) of every env with a DQN preset
DQN_SHAPES = {"CartPole-v1": (4, 2), "Acrobot-v1": (6, 3), "MountainCar-v0": (2, 3),
              "LunarLander-v3": (8, 4)}


def dqn_agent(env: str, fast: bool, **settings) -> DQN:
    """A DQN of the preset's network shape, its buffer filled with random transitions."""
    obs_dim, n = DQN_SHAPES[env]
    preset = builtin_presets("dqn").get(env, {})
    s = DQN.settings_type(env=env, fast_update=fast, buffer_size=1024, lr=3e-3,
                          hidden=tuple(preset["hidden"]) if "hidden" in preset else None,
                          **settings)
    torch.manual_seed(0)
    agent = DQN(s, gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32),
                gym.spaces.Discrete(n), np.random.default_rng(0))
    rng, buf, m = np.random.default_rng(1), agent.buffer, 512
    buf.obs[:m] = rng.standard_normal((m, obs_dim))
    buf.next_obs[:m] = rng.standard_normal((m, obs_dim))
    buf.actions[:m] = rng.integers(0, n, m)
    buf.rewards[:m] = 3.0 * rng.standard_normal(m)  # |Q - y| on both sides of Huber's 1
    buf.terminated[:m] = rng.random(m) < 0.1
    buf.discounts[:m] = 0.99
    buf.size = buf.pos = m
    with torch.no_grad():  # a target apart from Q, so that the argmax of Double DQN matters
        for p in agent.q_target.parameters():
            p.add_(0.1 * torch.randn_like(p))
    return agent


@pytest.mark.parametrize("env, settings", [
    *((env, {}) for env in DQN_SHAPES),
    ("CartPole-v1", {"double_q": True}), ("CartPole-v1", {"loss": "mse"}),
    ("Acrobot-v1", {"max_grad_norm": 0.05}), ("Acrobot-v1", {"max_grad_norm": None}),
    ("MountainCar-v0", {"activation": "tanh", "double_q": True})])
def test_dqn_fast_update_takes_the_reference_steps(env, settings):
    """Four gradient steps from the same network and minibatches: DQN's hand-written step
    and its autograd reference report the same losses, Q and gradient norms and end at the
    same parameters and Adam moments, on every preset's shape, Double DQN, either loss and
    with or without clipping."""
    ends, metrics = [], []
    for fast in (True, False):
        agent = dqn_agent(env, fast, **settings)
        assert agent.fast() is fast
        metrics.append(steps(agent, 4))
        ends.append(learned_state(agent))
    assert set(metrics[0]) == set(metrics[1]) >= {"q_loss", "q_mean", "grad_norm", "epsilon"}
    for key, value in metrics[1].items():
        assert metrics[0][key] == pytest.approx(value, rel=1e-4, abs=1e-5), key
    assert_same_learning(*ends)


@pytest.mark.parametrize("cls", [SAC, TD3])
def test_clipped_gradient_norms_take_the_reference_steps(cls):
    """With max_grad_norm each optimizer's gradient is scaled to that norm first, on the
    flat buffer as clip_grad_norm_ does it over the parameters."""
    ends = []
    for fast in (True, False):
        torch.manual_seed(0)
        agent = filled(agent_for(cls, "Pendulum-v1", fast, max_grad_norm=0.05),
                       np.random.default_rng(1))
        torch.manual_seed(3)
        steps(agent, 2)
        ends.append(learned_state(agent))
    assert_same_learning(*ends)


def test_a_clipped_log_sigma_takes_the_reference_step():
    """Where log sigma is clipped to [LOG_STD_MIN, LOG_STD_MAX] (above, below, inside: one
    action each) its gradient stops, on the hand-written path as through autograd's clamp."""
    ends = []
    for fast in (True, False):
        torch.manual_seed(0)
        agent = filled(agent_for(SAC, "Hopper-v5", fast), np.random.default_rng(1))
        with torch.no_grad():
            agent.policy.head.bias[3:] = torch.tensor([3.0, -25.0, 0.0])
        torch.manual_seed(3)
        steps(agent, 2)
        ends.append(learned_state(agent))
    assert_same_learning(*ends)


@pytest.mark.parametrize("cls", [SAC, TD3])
def test_the_two_paths_continue_each_other(cls):
    """Fast, then the reference (the switch), a checkpoint loaded into a new agent, fast
    again: the parameters and Adam's state of four reference steps; the numpy actor acts on
    the parameters as they move (it views the flat buffer)."""
    torch.manual_seed(0)
    agent = filled(agent_for(cls, "Hopper-v5", True), np.random.default_rng(1))
    torch.manual_seed(0)
    again = agent_for(cls, "Hopper-v5", True)
    torch.manual_seed(0)
    ref = filled(agent_for(cls, "Hopper-v5", False), np.random.default_rng(1))
    torch.manual_seed(3)
    steps(ref, 4)
    torch.manual_seed(3)
    steps(agent, 1)
    with reference.reference_paths():
        steps(agent, 1)
    again.load_checkpoint(*agent.state_for_checkpoint())
    steps(again, 2)
    assert again.fast_step is not None
    assert_same_learning(learned_state(again), learned_state(ref))
    first = next(iter(again.policy.parameters()))
    assert np.shares_memory(again.actor.numpy[0][0], first.detach().numpy())


@pytest.mark.parametrize("make", [
    lambda: filled(agent_for(SAC, "Pendulum-v1", True), np.random.default_rng(1)),
    lambda: filled(agent_for(TD3, "Pendulum-v1", True), np.random.default_rng(1)),
    lambda: dqn_agent("CartPole-v1", True)])
def test_the_reference_switch_reaches_the_off_policy_update(make):
    agent = make()
    assert agent.fast()
    with reference.reference_paths():
        assert not agent.fast()
        steps(agent, 1)
        assert agent.fast_step is None  # the autograd step took it


@pytest.mark.parametrize("policy_cls, actor_cls", [(SquashedGaussianPolicy, SquashedActor),
                                                   (DeterministicPolicy, NoisyActor)])
def test_numpy_actors_act_as_the_torch_policy(policy_cls, actor_cls):
    low, high = np.array([-2.0, 0.0], np.float32), np.array([2.0, 1.0], np.float32)
    policy = policy_cls(4, 2, (32, 32), "relu", low, high)
    obs = np.random.default_rng(0).standard_normal((16, 4)).astype(np.float32)
    fast = actor_cls(policy, np.random.default_rng(0))
    with reference.reference_paths():
        ref = actor_cls(policy, np.random.default_rng(0))
    assert fast.numpy is not None and ref.numpy is None
    with torch.no_grad():
        unit = policy(torch.from_numpy(obs)).numpy()
    for actor in (fast, ref):
        a, env_a = actor.act(obs, deterministic=True)
        np.testing.assert_allclose(a, unit, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(env_a, low + (unit + 1) * (high - low) / 2, rtol=1e-5,
                                   atol=1e-6)
    a_fast, _ = fast.act(obs)  # sampled: the same noise, inside the box
    a_ref, _ = ref.act(obs)
    np.testing.assert_allclose(a_fast, a_ref, rtol=1e-4, atol=1e-5)
    assert np.all(np.abs(a_fast) <= 1.0)


def test_squashed_log_prob_is_the_change_of_variables():
    """log pi(a|s) of a = tanh(u) equals log N(u) - sum log(1 - tanh(u)^2), computed here the
    plain way from torch's Normal."""
    torch.manual_seed(0)
    policy = SquashedGaussianPolicy(3, 2, (16,), "tanh", np.full(2, -1, np.float32),
                                    np.ones(2, np.float32))
    obs = torch.randn(256, 3)
    torch.manual_seed(1)
    a, log_prob = policy.sample(obs)
    mean, log_std = policy.mean_log_std(obs)
    u = torch.atanh(a.clamp(-1 + 1e-6, 1 - 1e-6))
    plain = (torch.distributions.Normal(mean, log_std.exp()).log_prob(u)
             - torch.log(1 - torch.tanh(u) ** 2)).sum(-1)
    keep = a.abs().max(-1).values < 0.999  # where atanh is well conditioned
    torch.testing.assert_close(log_prob[keep], plain[keep], rtol=1e-3, atol=1e-3)


def test_epsilon_greedy_explores_at_its_rate():
    from rlfoundations.nn import CategoricalPolicy

    q = CategoricalPolicy(2, 4, (8,))
    actor = EpsilonGreedyActor(q, np.random.default_rng(0))
    obs = np.zeros((20_000, 2), np.float32)
    greedy, _ = actor.act(obs, deterministic=True)
    actor.epsilon = 0.2
    a, _ = actor.act(obs)
    # random actions are greedy a quarter of the time: P(a != greedy) = 0.2 * 3/4
    assert abs(np.mean(a != greedy) - 0.15) < 0.01


def test_dqn_epsilon_schedule_and_target_updates():
    s = settings_for("dqn", env="CartPole-v1", total_timesteps=1000, exploration_fraction=0.5,
                     exploration_final_eps=0.1, target_update_interval=100, save=False)
    agent = DQN(s, gym.spaces.Box(-1, 1, (4,)), gym.spaces.Discrete(2),
                np.random.default_rng(0))
    agent.env_steps = 250
    assert agent.epsilon() == pytest.approx(1.0 - 0.9 * 0.5)
    agent.env_steps = 900
    assert agent.epsilon() == pytest.approx(0.1)
    with torch.no_grad():
        agent.policy.net[0].weight.add_(1.0)
    agent.env_steps = 99
    agent.before_steps()
    assert not torch.equal(agent.q_target.net[0].weight, agent.policy.net[0].weight)
    agent.env_steps = 112
    agent.before_steps()  # the copy at the first round past 100, counted from 100
    assert torch.equal(agent.q_target.net[0].weight, agent.policy.net[0].weight)
    assert agent._targets_at == 100


SMOKE = {"dqn": dict(env="CartPole-v1", total_timesteps=600, learning_starts=200,
                     train_freq=4, gradient_steps=1, batch_size=32, hidden=(32, 32),
                     steps_per_batch=200),
         "sac": dict(env="Pendulum-v1", total_timesteps=300, learning_starts=100,
                     batch_size=64, hidden=(32, 32), steps_per_batch=100),
         "td3": dict(env="Pendulum-v1", total_timesteps=300, learning_starts=100,
                     batch_size=64, hidden=(32, 32), steps_per_batch=100)}


@pytest.mark.parametrize("algo", list(SMOKE))
def test_each_algorithm_trains_saves_and_evaluates(tmp_path, algo):
    run = tmp_path / algo
    summary = train(algo, run_dir=str(run), eval_every=200, eval_episodes=2, quiet=True,
                    **SMOKE[algo])
    assert summary["env_steps"] == SMOKE[algo]["total_timesteps"]
    rows = read_progress(run)
    updates = [r for r in rows if r["kind"] == "update"]
    learn_from = SMOKE[algo]["learning_starts"]
    assert updates[-1]["grad_steps"] > 0 and updates[-1]["q_loss"] == updates[-1]["q_loss"]
    assert all(r["q_loss"] is None or r["q_loss"] != r["q_loss"] for r in updates
               if r["env_steps"] <= learn_from)  # no loss before learning starts
    assert [r["env_steps"] for r in rows if r["kind"] == "eval"][-1] == summary["env_steps"]
    policy, config = load_policy(run)
    assert config["algo"] == algo
    assert type(policy).__name__ == {"dqn": "CategoricalPolicy",
                                     "sac": "SquashedGaussianPolicy",
                                     "td3": "DeterministicPolicy"}[algo]
    assert main(["eval", str(run), "--episodes", "2"]) == 0


class Crash(RuntimeError):
    pass


def test_a_crashed_sac_run_resumes_with_its_buffer(tmp_path):
    """A crash at the 4th batch; the resume starts from the checkpoint of the 2nd with the
    buffer as it was there, and completes the budget with no duplicate row."""
    run = tmp_path / "sac"
    settings = settings_for("sac", run_dir=str(run), checkpoint_every=2, eval_every=0,
                            quiet=True, **SMOKE["sac"] | {"total_timesteps": 600})
    trainer = Trainer(settings)
    real, calls = trainer.agent.update, []

    def update(batch):
        calls.append(1)
        if len(calls) == 4:
            raise Crash("the machine went down")
        return real(batch)

    trainer.agent.update = update
    with pytest.raises(Crash):
        trainer.run()
    tensors, state = load(run / CHECKPOINT_FILE)
    assert state["agent"]["env_steps"] == 200 and state["agent"]["buffer"]["size"] == 200
    again = Trainer(settings, resume=True)
    assert len(again.agent.buffer) == 200
    np.testing.assert_array_equal(again.agent.buffer.obs[:200], tensors["replay.obs"].numpy())
    again._close_envs()
    summary = resume(run, quiet=True)
    assert summary["env_steps"] == 600
    rows = read_progress(run)
    updates = [r["update"] for r in rows if r["kind"] == "update"]
    assert updates == list(range(1, 7))
    episodes = [r["episode"] for r in rows if r["kind"] == "episode"]
    assert episodes == list(range(1, len(episodes) + 1))


def test_a_buffer_this_machine_cannot_hold_is_one_line(tmp_path, capsys):
    run = tmp_path / "big"
    code = main(["train", "sac", "--env", "Pendulum-v1", "--buffer-size", "2000000000",
                 "--run-dir", str(run), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert "replay buffer of 2,000,000,000 transitions" in err[0] and "GiB" in err[0]
    assert not run.exists()


def test_dqn_refuses_a_box_and_sac_an_unbounded_or_discrete_space():
    with pytest.raises(TypeError, match="Discrete"):
        DQN(settings_for("dqn", save=False), *spaces(3, 1), np.random.default_rng(0))
    with pytest.raises(TypeError, match="Box"):
        SAC(settings_for("sac", save=False), gym.spaces.Box(-1, 1, (3,)),
            gym.spaces.Discrete(2), np.random.default_rng(0))
    with pytest.raises(ValueError, match="unbounded"):
        TD3(settings_for("td3", save=False), gym.spaces.Box(-1, 1, (3,)),
            gym.spaces.Box(-np.inf, np.inf, (1,)), np.random.default_rng(0))


def test_the_buffer_keeps_raw_observations_and_samples_them_normalized():
    """With normalize_obs the actor moves the statistics as it acts; the buffer stores what
    the env returned, and a minibatch is normalized with the statistics of when it is drawn."""
    trainer = Trainer(settings_for("sac", save=False, normalize_obs=True, eval_every=0,
                                   **SMOKE["sac"] | {"learning_starts": 1000}))
    agent = trainer.agent
    batch = agent.collect(trainer.collector)
    n = len(agent.buffer)
    valid = batch.valid[:, 0]
    np.testing.assert_array_equal(agent.buffer.obs[:n], batch.obs[:-1, 0][valid])
    stored = agent.buffer.obs[:n]  # Pendulum's raw (cos, sin, velocity): cos^2 + sin^2 = 1
    np.testing.assert_allclose(stored[:, 0] ** 2 + stored[:, 1] ** 2, 1.0, atol=1e-5)
    assert agent.obs_normalizer is not None and agent.obs_normalizer.rms.count > n / 2
    data = agent.sample()
    raw = agent.buffer.obs[: agent.buffer.size]
    normalized = agent.obs_normalizer.normalize(raw)
    rows = {tuple(np.round(r, 5)) for r in normalized}
    assert all(tuple(np.round(r, 5)) in rows for r in data["obs"].numpy())
    assert not np.allclose(normalized, raw)
    trainer._close_envs()


def test_weight_gradients_are_the_same_bit_for_bit_at_one_and_two_threads():
    """``weight_grad`` at the narrow layers of the presets (11 or 17 observations in, 6
    actions out, a critic's 1) and the wide ones (TD3's 400 by 300, SAC's 256 by 256), in an
    MLP's (out, in) layout and the stacked critics' (K, in, out): the same bytes at one and
    two threads (where dh^T h would differ)."""
    g = torch.Generator().manual_seed(0)
    before = torch.get_num_threads()
    cases = []
    for n_in, n_out in ((11, 256), (17, 400), (256, 6), (300, 6), (256, 12), (300, 1),
                        (400, 300), (256, 256)):
        h, dh = torch.randn(256, n_in, generator=g), torch.randn(256, n_out, generator=g)
        cases.append((torch.empty(n_out, n_in).t(), h, dh))  # an nn.Linear's gradient
        cases.append((torch.empty(2, n_in, n_out), h.expand(2, -1, -1), torch.stack([dh, -dh])))
    results = []
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            for out, h, dh in cases:
                offpolicy_fast.weight_grad(out, h, dh)
                results.append(out.clone())
    finally:
        torch.set_num_threads(before)
    half = len(cases)
    for (_, h, dh), one, two in zip(cases, results[:half], results[half:], strict=True):
        torch.testing.assert_close(one, h.mT @ dh, rtol=1e-5, atol=1e-4)
        assert torch.equal(one, two), tuple(one.shape)


@pytest.mark.slow
@pytest.mark.parametrize("cls, env", [(SAC, "Hopper-v5"), (TD3, "HalfCheetah-v5")])
def test_the_fast_step_is_the_same_bit_for_bit_at_one_and_two_threads(cls, env):
    """The thread chooser offers two threads only where the numbers do not change: the
    hand-written step's kernels keep that promise (at shapes where a narrow weight gradient,
    11 observations or 6 actions, would split its sum between the threads)."""
    ends = []
    before = torch.get_num_threads()
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            torch.manual_seed(0)
            agent = filled(agent_for(cls, env, True), np.random.default_rng(1))
            agent.grad_steps = 1  # TD3: a step with the actor's
            torch.manual_seed(3)
            steps(agent, 1)
            ends.append(learned_state(agent))
    finally:
        torch.set_num_threads(before)
    assert ends[0].keys() == ends[1].keys()
    for key in ends[0]:
        assert torch.equal(ends[0][key], ends[1][key]), key
