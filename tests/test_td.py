"""Tabular TD learning against the exact answers, and the textbook's figures reproduced
(Sutton and Barto, 2nd edition): Example 6.2, Example 6.6, Figure 6.5, Figure 7.2 and
Figure 12.6. Expected numbers are read off the book's figures; the margins allow for the
runs averaged here (100 to 1,000)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from rlfoundations.mdp.examples import from_gymnasium, make
from rlfoundations.mdp.model import TabularMDP
from rlfoundations.mdp.policies import softmax_policy
from rlfoundations.mdp.solvers import policy_evaluation, value_iteration
from rlfoundations.td import (
    CONTROL_ALGOS,
    Schedule,
    greedy_values,
    learn_q,
    soft_value_iteration,
)
from rlfoundations.td.prediction import predict_v
from rlfoundations.td.presets import builtin_td_presets, check_presets, preset_for
from rlfoundations.td.problems import maximization_bias, random_policy, random_walk
from rlfoundations.td.sampling import Sampler


# ------------------------------------------------------------------ the sampler
def test_the_sampler_draws_next_states_with_the_models_probabilities():
    mdp = make("frozenlake")
    runs = 60_000
    sampler = Sampler(mdp, runs, np.random.default_rng(0))
    sampler.state[:] = 6
    nxt, r, terminated, truncated = sampler.step(np.full(runs, 1))
    want = mdp.P[6 * mdp.A + 1].toarray().ravel()
    freq = np.bincount(nxt, minlength=mdp.S) / runs
    assert np.abs(freq - want).max() < 4 * np.sqrt(0.25 / runs)
    assert np.array_equal(terminated, mdp.terminal[nxt]) and not truncated.any()


def test_missing_mass_ends_the_episode_and_noise_is_added_to_rewards():
    P = sp.csr_matrix(np.array([[0.75, 0.0], [0.0, 1.0]]))  # s0 stays with 0.75, else ends
    mdp = TabularMDP(P, np.array([[1.0], [0.0]]), 0.9, initial=[1.0, 0.0], terminal=[1],
                     missing_mass="terminates")
    runs = 40_000
    sampler = Sampler(mdp, runs, np.random.default_rng(1), reward_std=np.array([[2.0], [0]]))
    nxt, r, terminated, _ = sampler.step(np.zeros(runs, dtype=np.int64))
    assert abs(terminated.mean() - 0.25) < 0.01 and (nxt[~terminated] == 0).all()
    assert abs(r.mean() - 1.0) < 0.05 and abs(r.std() - 2.0) < 0.05


def test_episodes_are_cut_after_max_episode_steps():
    walk = random_walk(5)
    sampler = Sampler(walk, 10, np.random.default_rng(0), max_episode_steps=1)
    _, _, terminated, truncated = sampler.step(np.zeros(10, dtype=np.int64))
    assert not terminated.any() and truncated.all()


@pytest.mark.parametrize("case", ["no start", "no action", "nan reward"])
def test_an_mdp_a_learner_cannot_run_on_is_one_clear_line(case):
    P = sp.csr_matrix(np.eye(2).repeat(2, axis=0))  # S=2, A=2: every action stays
    R = np.array([[1.0, 0.0], [0.0, 0.0]])
    if case == "no start":
        mdp = TabularMDP(P, R, 0.9, initial=[0.0, 1.0], terminal=[1])
        match = "no start state"
    elif case == "no action":
        with pytest.raises(ValueError, match="available action"):
            TabularMDP(P, R, 0.9, action_mask=[[True, True], [False, False]])
        return
    else:
        with pytest.raises(ValueError, match="(?i)nan|finite"):
            TabularMDP(P, np.array([[np.nan, 0.0], [0.0, 0.0]]), 0.9)
        return
    with pytest.raises(ValueError, match=match) as err:
        learn_q(mdp, runs=2, episodes=1)
    assert "\n" not in str(err.value)


def test_schedules():
    k = np.array([0, 5, 10, 20])
    assert Schedule.parse("0.1")(k).tolist() == [0.1] * 4
    assert np.allclose(Schedule.parse("linear:1.0:0.0:10")(k), [1.0, 0.5, 0.0, 0.0])
    assert np.allclose(Schedule.parse("exponential:1.0:0.2:0.5")(k), [1.0, 0.2**1, 0.2, 0.2])
    with pytest.raises(ValueError, match="schedule 'cubic:1'"):
        Schedule.parse("cubic:1")


# ------------------------------------------------------------------ exact answers
def test_greedy_values_agree_with_policy_evaluation():
    rng = np.random.default_rng(0)
    for mdp in (make("frozenlake"), make("gridworld")):
        actions = rng.integers(0, mdp.A, size=(5, mdp.S))
        V = greedy_values(mdp, actions)
        for i in range(5):
            pi = np.eye(mdp.A)[actions[i]]
            assert np.allclose(V[i], policy_evaluation(mdp, pi).V, atol=1e-9)


def test_a_greedy_policy_that_never_ends_has_no_value_at_gamma_1():
    walk = random_walk(5)
    right = np.ones((1, walk.S), dtype=np.int64)
    assert np.allclose(greedy_values(walk, right)[0, 1:-1], 1.0)  # every state exits right
    loop = right.copy()
    loop[0, 3] = 0  # C -> B -> C -> ...: states A..C never end; D and E still exit right
    V = greedy_values(walk, loop)[0]
    assert np.isnan(V[1:4]).all() and np.allclose(V[4:6], 1.0)


def test_soft_value_iteration_recovers_v_star_as_tau_goes_to_zero():
    mdp = make("gridworld")
    v_star = value_iteration(mdp, tol=1e-12).V
    bound = np.log(mdp.A) / (1 - mdp.gamma)
    gaps = []
    for tau in (1.0, 0.1, 0.01, 0.001):
        V, Q = soft_value_iteration(mdp, tau)
        gap = V - v_star
        assert (gap >= -1e-8).all() and (gap <= tau * bound + 1e-8).all()
        gaps.append(gap.max())
        # its optimal policy is the lesson's softmax(Q / tau), and V = E_pi[Q - tau log pi]
        pi = softmax_policy(Q, tau)
        with np.errstate(divide="ignore", invalid="ignore"):
            soft = np.where(pi > 0, pi * (Q - tau * np.log(pi)), 0.0).sum(1)
        assert np.allclose(soft, V, atol=1e-8)
    assert gaps == sorted(gaps, reverse=True) and gaps[-1] < 1e-2


def test_soft_q_learning_learns_the_soft_q_star():
    mdp = make("three-state")
    tau = 0.5
    # soft Q-learning is off-policy: a uniform behaviour (epsilon = 1) visits every pair
    res = learn_q(mdp, algo="soft-q", runs=20, episodes=300, alpha=0.1,
                  epsilon=Schedule(1.0), temperature=Schedule(tau), max_episode_steps=30)
    _, Q_soft = soft_value_iteration(mdp, tau)
    err = np.abs(res.Q - Q_soft[None]).max(axis=(1, 2))
    assert np.median(err) < 0.05 * np.abs(Q_soft).max()
    assert np.median(res.q_error[:, -1]) < np.median(res.q_error[:, 0])


# ------------------------------------------------------------------ the book
def test_example_6_2_td_beats_constant_alpha_mc_on_the_random_walk():
    """Figure 6.2 (right): the true values are 1/6 ... 5/6; after 100 episodes TD(0) with
    alpha = 0.05 is near 0.05 RMS, below every constant-alpha MC curve (0.08 to 0.13)."""
    walk = random_walk(5)
    pi = random_policy(walk)
    assert np.allclose(policy_evaluation(walk, pi).V[1:-1], np.arange(1, 6) / 6)
    alphas = {"td0": [0.05, 0.1, 0.15], "mc": [0.01, 0.02, 0.03, 0.04]}
    late = {}
    for algo, grid in alphas.items():
        res = predict_v(walk, pi, algo, runs=100 * len(grid), episodes=100,
                        alpha=np.repeat(grid, 100), v_init=0.5)
        curves = res.rms.reshape(len(grid), 100, -1).mean(axis=1)
        assert np.all(curves[:, 0] < 0.24)  # from 0.236 at V = 0.5
        late[algo] = curves[:, 90:].mean(axis=1)
    assert late["td0"][0] < 0.065
    assert 0.06 < late["mc"].min() < 0.14
    assert late["td0"].min() < 0.8 * late["mc"].min()


def test_example_6_6_cliff_walking_sarsa_safe_q_learning_optimal():
    """epsilon = 0.1, alpha = 0.5: SARSA earns about -25 a episode online, Q-learning about
    -50 (it walks the cliff's edge and falls when it explores); Q-learning's greedy policy
    is the optimal path (-13), SARSA's the safe one further up."""
    cliff = from_gymnasium("CliffWalking-v1", 1.0)
    common = {"runs": 30, "episodes": 300, "alpha": 0.5, "epsilon": Schedule(0.1)}
    sarsa = learn_q(cliff, algo="sarsa", **common)
    q = learn_q(cliff, algo="q-learning", **common)
    online_sarsa, online_q = np.mean(sarsa.returns[:, 100:]), np.mean(q.returns[:, 100:])
    assert -35 < online_sarsa < -18 and -62 < online_q < -40
    assert online_sarsa > online_q + 15
    assert q.V_star_start == -13.0
    assert np.mean(q.greedy_value[:, -1] == -13.0) >= 0.9
    safe = sarsa.greedy_value[:, -1]
    assert np.nanmedian(safe) <= -15.0  # a longer, safer path


@pytest.mark.filterwarnings("error::RuntimeWarning")  # its masked actions: no warning printed
def test_figure_6_5_maximization_bias_q_learning_prefers_left_double_q_does_not():
    """From A, left leads to B, whose ten actions pay N(-0.1, 1): left is worse, and the
    epsilon-greedy optimum takes it 5% of the time. Q-learning's max over noisy estimates
    takes it far more often early on; Double Q-learning stays near 5%."""
    mdp, noise = maximization_bias()
    common = {"runs": 1000, "episodes": 300, "alpha": 0.1, "epsilon": Schedule(0.1),
              "reward_std": noise}
    left = {}
    for algo in ("q-learning", "double-q"):
        res = learn_q(mdp, algo=algo, **common)
        counts = res.start_action_counts  # (runs, episodes, A): the first action at A
        left[algo] = counts[:, :, 0].mean(axis=0)
    assert left["q-learning"][:50].max() > 0.55
    assert left["double-q"][100:].mean() < 0.12
    assert left["q-learning"][:50].mean() > 2 * left["double-q"][:50].mean()


def test_double_q_counts_each_tables_own_updates_in_its_step_size():
    """alpha / N(s,a)^omega with N the updates of the table being updated: one step from s0
    to the end paying 1, so after k updates of its own a table holds
    1 - prod_{j<=k} (1 - alpha / j^omega), however the coin interleaved the two tables."""
    from rlfoundations.td.control import ControlSettings, _Control

    P = sp.csr_matrix(np.array([[0.0, 1.0], [0.0, 1.0]]))
    mdp = TabularMDP(P, np.array([[1.0], [0.0]]), 0.9, initial=[1.0, 0.0], terminal=[1])
    episodes, alpha, omega = 9, 0.8, 0.75
    control = _Control(mdp, ControlSettings(algo="double-q", runs=40, episodes=episodes,
                                            alpha=alpha, omega=omega, epsilon=Schedule(0.0)))
    control.run()
    assert control.Q2 is not None
    after = 1 - np.cumprod(1 - alpha / np.arange(1, episodes + 1) ** omega)
    after = np.concatenate([[0.0], after])  # after[k]: the value after k own updates
    q1, q2 = control.Q[:, 0, 0], control.Q2[:, 0, 0]
    k1 = np.abs(q1[:, None] - after[None]).argmin(1)
    assert 0 < k1.min() and k1.max() < episodes  # the coin gave both tables some updates
    np.testing.assert_allclose(q1, after[k1], rtol=0, atol=1e-12)
    np.testing.assert_allclose(q2, after[episodes - k1], rtol=0, atol=1e-12)


def _best_over_alpha(algo: str, alphas: list[float], runs: int = 50, **kwargs) -> float:
    walk = random_walk(19, left_reward=-1.0)
    res = predict_v(walk, random_policy(walk), algo, runs=runs * len(alphas), episodes=10,
                    alpha=np.repeat(alphas, runs), **kwargs)
    curves = res.rms.reshape(len(alphas), runs, -1).mean(axis=(1, 2))
    return float(np.nan_to_num(curves, nan=np.inf).min())  # a diverging step size: inf


def test_figure_7_2_intermediate_n_do_best_on_the_19_state_walk():
    """RMS error over the first 10 episodes, best step size for each n: n = 4 lowest (about
    0.25), n = 1 higher (about 0.3), n = 512 (Monte Carlo here) far higher (about 0.5)."""
    alphas = [0.1, 0.2, 0.4, 0.6, 0.8, 1.0]
    best = {n: _best_over_alpha("n-step-td", alphas, n=n) for n in (1, 4, 512)}
    assert 0.2 < best[4] < 0.31
    assert best[4] < best[1] - 0.03 and best[4] < best[512] - 0.15


def test_figure_12_6_td_lambda_intermediate_lambda_does_best():
    """Online TD(lambda), accumulating traces, same walk and measure: lambda = 0.8 beats
    lambda = 0 (TD(0)) and lambda = 1; TD(lambda = 0) is TD(0), number for number."""
    alphas = [0.1, 0.2, 0.4, 0.6, 0.8]
    best = {lam: _best_over_alpha("td-lambda", alphas, lam=lam) for lam in (0.0, 0.8, 1.0)}
    assert best[0.8] < best[0.0] - 0.03 and best[0.8] < best[1.0] - 0.1
    walk = random_walk(19, left_reward=-1.0)
    a = predict_v(walk, random_policy(walk), "td-lambda", runs=20, episodes=5, lam=0.0)
    b = predict_v(walk, random_policy(walk), "td0", runs=20, episodes=5)
    assert np.array_equal(a.V, b.V)


def test_n_step_sarsa_with_n_1_is_sarsa():
    grid = make("small-gridworld")
    a = learn_q(grid, algo="sarsa", runs=10, episodes=20, alpha=0.5)
    b = learn_q(grid, algo="n-step-sarsa", n=1, runs=10, episodes=20, alpha=0.5)
    assert np.array_equal(a.Q, b.Q) and np.array_equal(a.returns, b.returns)


# ------------------------------------------------------------------ presets
def test_the_presets_load_and_fill_what_the_caller_leaves_out():
    table = builtin_td_presets()
    for name in ("frozenlake8x8", "taxi"):
        assert set(CONTROL_ALGOS) <= set(table[name]), name
    lake = make("frozenlake8x8")
    want = preset_for(lake, "q-learning")
    assert want["episodes"] > 2 and want["omega"]
    got = learn_q(lake, algo="q-learning", runs=2, episodes=2).settings
    assert got is not None and got.episodes == 2  # the caller's, over the preset's
    assert (got.alpha, got.omega, got.epsilon) == (want["alpha"], want["omega"], want["epsilon"])
    plain = learn_q(lake, preset="none", runs=2, episodes=2).settings
    assert plain is not None and plain.omega is None and plain.epsilon == Schedule(0.1)
    for algo in CONTROL_ALGOS:  # every entry runs (a number is a constant schedule)
        assert learn_q(lake, algo=algo, runs=1, episodes=1).returns.shape == (1, 1)
    assert preset_for(lake.with_gamma(0.9), "q-learning") == {}  # tuned at gamma 0.99 only
    assert preset_for(make("frozenlake"), "q-learning") == {}  # the 4x4 lake has none


MATCH = {"name": "m", "states": 2, "actions": 1, "gamma": 0.9}


@pytest.mark.parametrize("doc, words", [
    ({"m": {"sarsa": {}}}, "'matches' must give exactly"),
    ({"m": {"matches": {**MATCH, "size": 1}}}, "'matches' must give exactly"),
    ({"m": {"matches": MATCH, "sarsaa": {}}}, "unknown algorithm 'sarsaa'"),
    ({"m": {"matches": MATCH, "sarsa": {"alpah": 0.1}}}, "unknown setting 'alpah'"),
    ({"m": {"matches": MATCH, "sarsa": {"omega": 0.3}}}, "omega must be"),
    ({"m": {"matches": MATCH, "sarsa": {"episodes": 1.5}}}, "episodes must be an integer"),
    ({"m": {"matches": MATCH, "sarsa": {"epsilon": "cubic"}}}, "schedule 'cubic'"),
])
def test_a_bad_preset_is_one_line(doc, words):
    with pytest.raises(ValueError) as err:
        check_presets(doc, "presets")
    assert words in str(err.value) and "\n" not in str(err.value)


# ------------------------------------------------------------------ the command line
def test_rlf_td_prints_the_figures_and_writes_the_curves(tmp_path, capsys):
    import json

    from rlfoundations.cli import main
    from rlfoundations.td import optimal_q

    out = tmp_path / "td"
    assert main(["td", "q-learning", "--env", "small-gridworld", "--runs", "20",
                 "--episodes", "60", "--alpha", "0.5", "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["v_star_at_start"] == pytest.approx(optimal_q(make("small-gridworld"))[1])
    assert summary["online_return_last_10pct_ci"][0] <= summary["online_return_last_10pct"]
    lines = (out / "curves.csv").read_text().splitlines()
    assert lines[0] == "episode,online_return,q_error_inf" and len(lines) == 61
    assert (out / "curves.png").read_bytes()[:4] == b"\x89PNG"
    assert main(["td", "td0", "--env", "FrozenLake-v1", "--runs", "5", "--episodes", "3"]) == 0
    assert "rms error" in capsys.readouterr().out


@pytest.mark.parametrize("argv, words", [
    (["--runs", "0"], "runs must be >= 1"),
    (["--epsilon", "cubic"], "schedule 'cubic'"),
    (["--env", "nowhere"], "unknown MDP 'nowhere'"),
    (["--omega", "0.3"], "omega must be 0 (no 1/N(s,a) factor) or in (0.5, 1]"),
])
def test_rlf_td_bad_input_is_one_line(argv, words, capsys):
    from rlfoundations.cli import main

    assert main(["td", "sarsa", "--episodes", "2", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("rlf: error: ") and words in err and "\n" not in err


def test_rlf_td_applies_the_preset_and_options_override_it(tmp_path, capsys):
    import json

    from rlfoundations.cli import main

    base = ["td", "expected-sarsa", "--env", "frozenlake8x8", "--runs", "2", "--episodes", "2",
            "--json"]
    want = preset_for(make("frozenlake8x8"), "expected-sarsa")
    assert main(base) == 0
    got = json.loads(capsys.readouterr().out)["settings"]
    assert got["episodes"] == 2 and got["temperature"] == str(want["temperature"])
    assert got["behaviour"] == want["behaviour"]
    assert got["omega"] == want["omega"] and got["alpha"] == str(want["alpha"])
    assert main([*base, "--alpha", "linear:0.5:0.1:2", "--omega", "0"]) == 0
    got = json.loads(capsys.readouterr().out)["settings"]
    assert got["alpha"] == "linear:0.5:0.1:2" and got["omega"] == 0
    assert got["temperature"] == str(want["temperature"])
    assert main([*base, "--preset", "none"]) == 0
    assert json.loads(capsys.readouterr().out)["settings"]["omega"] is None
    bad = tmp_path / "bad.json"
    bad.write_text('{"alpha": 0.1, "epsilom": 0.2}')
    assert main([*base, "--preset", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert "unknown setting 'epsilom'" in err and "\n" not in err


@pytest.mark.parametrize("doc, words", [
    ('"transitions": [["a", 0, "end", 1.0, 1.0]], "initial": [0, 1], "terminal": ["end"]',
     "no start state"),
    ('"transitions": [["a", 0, "end", 1.0, 1.0]], "action_mask": [[false], [true]]',
     "without an available action"),
    ('"transitions": [["a", 0, "end", 1.0, NaN]], "terminal": ["end"]',
     "reward must be a finite number"),
])
def test_rlf_td_on_an_mdp_it_cannot_learn_on_is_one_line(doc, words, tmp_path, capsys):
    from rlfoundations.cli import main

    path = tmp_path / "m.json"
    path.write_text('{"gamma": 0.9, "states": ["a", "end"], "actions": 1, ' + doc + "}")
    assert main(["td", "q-learning", "--env", str(path), "--runs", "2", "--episodes", "2"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("rlf: error: ") and words in err and "\n" not in err


def test_the_cli_offers_every_algorithm():
    from typing import get_args

    from rlfoundations.cli.td import TDAlgo
    from rlfoundations.td.control import CONTROL_ALGOS
    from rlfoundations.td.prediction import PREDICTION_ALGOS

    assert set(get_args(TDAlgo)) == set(CONTROL_ALGOS) | set(PREDICTION_ALGOS)
