"""Solvers: textbook reference values, hand-worked numbers, and properties on random MDPs."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st

from rlfoundations.mdp import (
    TabularMDP,
    advantage,
    bellman_residual,
    epsilon_greedy_policy,
    greedy_policy,
    modified_policy_iteration,
    policy_evaluation,
    policy_iteration,
    q_from_v,
    softmax_policy,
    uniform_policy,
    value_iteration,
)
from rlfoundations.mdp import examples as ex

H = settings(max_examples=25, deadline=None)


# ------------------------------------------------------ reference values
def test_gridworld_random_policy_fig_3_2():
    g = ex.gridworld()
    for method in ("exact", "iterative"):
        V = policy_evaluation(g, uniform_policy(g.action_mask), method=method, tol=1e-6).V
        V = V.reshape(5, 5)
        assert V[0, 0] == pytest.approx(3.3090, abs=5e-5)
        assert V[0, 1] == pytest.approx(8.7893, abs=5e-5)
        assert V[0, 3] == pytest.approx(5.3224, abs=5e-5)
        assert V[4, 4] == pytest.approx(-1.9752, abs=5e-5)


@pytest.mark.parametrize("solver", [value_iteration, policy_iteration, modified_policy_iteration])
def test_gridworld_optimal_fig_3_5(solver):
    V = solver(ex.gridworld()).V.reshape(5, 5)
    assert V[0, 1] == pytest.approx(10 / (1 - 0.9**5), abs=1e-5)
    assert V[0, 1] == pytest.approx(24.419, abs=5e-4)
    assert V[0, 0] == pytest.approx(21.977, abs=5e-4)
    assert V[4, 4] == pytest.approx(11.68, abs=5e-3)


def test_small_gridworld_random_policy_fig_4_1():
    sg = ex.small_gridworld()
    expected = np.array([[0, -14, -20, -22], [-14, -18, -20, -20],
                         [-20, -20, -18, -14], [-22, -20, -14, 0]], dtype=float)
    pi = uniform_policy(sg.action_mask)
    np.testing.assert_allclose(policy_evaluation(sg, pi).V.reshape(4, 4), expected, atol=1e-9)
    it = policy_evaluation(sg, pi, method="iterative", tol=1e-6)
    np.testing.assert_allclose(it.V.reshape(4, 4), expected, atol=1e-4)
    assert it.bound == np.inf  # gamma = 1: the stopping rule is not a bound
    gs = policy_evaluation(sg, pi, method="iterative", tol=1e-6, inplace=True)
    np.testing.assert_allclose(gs.V.reshape(4, 4), expected, atol=1e-4)
    assert gs.iterations < it.iterations  # Gauss-Seidel sweeps converge faster here


def test_small_gridworld_optimal_is_minus_steps_to_corner():
    V = value_iteration(ex.small_gridworld()).V.reshape(4, 4)
    r, c = np.indices((4, 4))
    np.testing.assert_array_equal(V, -np.minimum(r + c, 6 - r - c))
    np.testing.assert_array_equal(policy_iteration(ex.small_gridworld()).V.reshape(4, 4), V)


def test_three_state_hand_worked_value_iteration():
    res = value_iteration(ex.three_state(), iterations=3, trace=True)
    np.testing.assert_allclose(res.trace, [[0, 0, 0], [0.5, 0, 2.0], [0.95, 1.44, 3.8],
                                           [1.355, 2.9952, 5.42]], atol=1e-12)
    np.testing.assert_allclose(res.V, [1.355, 2.9952, 5.42], atol=1e-12)
    assert res.iterations == 3 and not res.converged
    # Q at V_3: s0 right = 0.9 (0.2 * 1.355 + 0.8 * 2.9952) = 2.400444
    assert res.Q[0, 1] == pytest.approx(2.400444, abs=1e-9)
    star = value_iteration(ex.three_state(), tol=1e-9)
    np.testing.assert_allclose(star.V, [15.41939322, 17.56097561, 20.0], atol=1e-8)
    np.testing.assert_array_equal(star.policy, [[0, 1]] * 3)


def test_gamblers_known_values():
    res = value_iteration(ex.gamblers(), tol=1e-12)
    assert res.V[25] == pytest.approx(0.16, abs=1e-9)
    assert res.V[50] == pytest.approx(0.4, abs=1e-9)
    assert res.V[75] == pytest.approx(0.64, abs=1e-9)
    g = ex.gamblers()
    assert not res.policy[~g.action_mask].any()  # no unavailable stake is ever chosen
    pi = policy_iteration(g)
    np.testing.assert_allclose(pi.V, res.V, atol=1e-9)


def test_gamma_one_without_terminal_raises_clear_error():
    P = np.zeros((1, 3, 3))
    P[0, 0, 0] = P[0, 1, 2] = P[0, 2, 1] = 1.0  # 0 self-loop, 1 <-> 2
    m = TabularMDP(P, np.array([[0.0], [-1.0], [-1.0]]), 1.0, terminal=None)
    pi = np.ones((3, 1))
    with pytest.raises(ValueError, match=r"gamma = 1 and the policy never reaches a terminal "
                                         r"state from 2 state\(s\): s=1, s=2"):
        policy_evaluation(m, pi)
    with pytest.raises(ValueError, match="never reaches a terminal state"):
        policy_evaluation(m, pi, method="iterative")
    # state 0 loops to itself with reward 0: terminal in all but name, so only 1 and 2 fail
    with pytest.raises(ValueError, match=r"no policy reaches a terminal state from 2 state\(s\): "
                                         r"s=1, s=2"):
        value_iteration(m)


def test_gamma_one_zero_reward_closed_class_has_value_zero():
    # state 0 is absorbing with zero reward (not marked terminal): V = 0 there, finite elsewhere
    P = np.zeros((1, 3, 3))
    P[0, 0, 0] = 1.0
    P[0, 1, 0] = P[0, 2, 1] = 1.0
    m = TabularMDP(P, np.array([[0.0], [-1.0], [-2.0]]), 1.0)
    V = policy_evaluation(m, np.ones((3, 1))).V
    np.testing.assert_allclose(V, [0.0, -1.0, -3.0])
    assert np.isfinite(V).all()


def test_improper_greedy_start_is_avoided_by_uniform_start():
    # Greedy w.r.t. R in the small gridworld bumps into walls forever; PI starts uniform.
    res = policy_iteration(ex.small_gridworld())
    assert res.converged and res.V.min() == -3.0


def test_argument_errors():
    m = ex.three_state()
    with pytest.raises(ValueError, match="tol must be a finite number >= 0, got -1"):
        value_iteration(m, tol=-1)
    with pytest.raises(ValueError, match="iterations must be >= 0, got -2"):
        value_iteration(m, iterations=-2)
    with pytest.raises(ValueError, match=r"V0 must have shape \(S,\) = \(3,\)"):
        value_iteration(m, V0=np.zeros(2))
    with pytest.raises(ValueError, match="method must be 'exact' or 'iterative', got 'lu'"):
        policy_evaluation(m, uniform_policy(m.action_mask), method="lu")
    with pytest.raises(ValueError, match="tol must be a finite number >= 0"):
        policy_evaluation(m, uniform_policy(m.action_mask), tol=float("nan"))
    with pytest.raises(ValueError, match="m must be >= 1, got 0"):
        modified_policy_iteration(m, m=0)
    with pytest.raises(ValueError, match="tol must be a finite number >= 0"):
        modified_policy_iteration(m, tol=-0.5)
    with pytest.raises(ValueError, match=r"V must have shape \(S,\) = \(3,\); got \(4,\)"):
        q_from_v(m, np.zeros(4))
    with pytest.raises(ValueError, match=r"V must have shape \(S,\) = \(3,\); got \(2,\)"):
        advantage(np.zeros((3, 2)), np.zeros(2))


def test_large_gamma_uses_gmres_and_matches_lu(monkeypatch):
    from rlfoundations.mdp import solvers

    mdp = _random_mdp(np.random.default_rng(3), 40, 3, 0.99)
    pi = uniform_policy(mdp.action_mask)
    lu = policy_evaluation(mdp, pi).V
    monkeypatch.setattr(solvers, "DIRECT_SOLVE_MAX_S", 10)
    np.testing.assert_allclose(policy_evaluation(mdp, pi).V, lu, atol=1e-9)


# ------------------------------------------------------------ policies
def test_policy_helpers():
    Q = np.array([[1.0, 3.0, 3.0], [0.0, -np.inf, 2.0]])
    np.testing.assert_array_equal(greedy_policy(Q), [[0, 1, 0], [0, 0, 1]])  # lowest index
    sm = softmax_policy(Q, 1.0)
    assert sm[1, 1] == 0.0
    np.testing.assert_allclose(sm.sum(axis=1), 1.0)
    np.testing.assert_allclose(sm[1, [0, 2]], np.exp([-2, 0]) / np.exp([-2, 0]).sum())
    np.testing.assert_allclose(softmax_policy(Q * 1000, 1e-3)[0], [0, 0.5, 0.5], atol=1e-12)
    np.testing.assert_allclose(softmax_policy(np.array([[1e308, -1e308]]), 1e-300), [[1, 0]])
    eg = epsilon_greedy_policy(Q, 0.3)
    np.testing.assert_allclose(eg, [[0.1, 0.8, 0.1], [0.15, 0.0, 0.85]])
    mask = np.array([[True, False, True], [True, True, True]])
    np.testing.assert_array_equal(greedy_policy(Q, mask), [[0, 0, 1], [0, 0, 1]])
    np.testing.assert_allclose(advantage(Q).max(axis=1), 0.0)


@pytest.mark.parametrize("t", [0.0, -1.0, float("nan")])
def test_softmax_temperature_error(t):
    with pytest.raises(ValueError, match=r"temperature must be > 0 \(finite\)"):
        softmax_policy(np.zeros((2, 2)), t)


def test_policy_helper_errors():
    with pytest.raises(ValueError, match=r"eps must be in \[0, 1\], got 1.5"):
        epsilon_greedy_policy(np.zeros((2, 2)), 1.5)
    with pytest.raises(ValueError, match=r"Q must have shape \(S, A\)"):
        greedy_policy(np.zeros(3))
    with pytest.raises(ValueError, match=r"Q\(s=0, a=1\) is NaN"):
        greedy_policy(np.array([[0.0, np.nan]]))
    with pytest.raises(ValueError, match="state s=1 has no available action"):
        greedy_policy(np.array([[0.0, 1.0], [-np.inf, -np.inf]]))
    with pytest.raises(ValueError, match=r"mask must have the shape of Q \(1, 2\)"):
        greedy_policy(np.zeros((1, 2)), np.ones((2, 2), bool))


# ---------------------------------------------------- random-MDP properties
def _random_mdp(rng, S, A, gamma, masked=False, terminal=False):
    P = rng.random((A, S, S)) * (rng.random((A, S, S)) < 0.5)
    P[:, np.arange(S), rng.integers(0, S, S)] += 0.1  # every row non-empty
    P /= P.sum(axis=2, keepdims=True)
    R = rng.normal(size=(S, A))
    mask = None
    if masked:
        mask = rng.random((S, A)) < 0.7
        mask[np.arange(S), rng.integers(0, A, S)] = True
    term = [0] if terminal else None
    return TabularMDP(P, R, gamma, action_mask=mask, terminal=term)


def _random_policy(rng, mdp):
    pi = rng.random((mdp.S, mdp.A)) * mdp.action_mask
    return pi / pi.sum(axis=1, keepdims=True)


mdps = st.builds(
    lambda seed, S, A, gamma, masked, terminal: _random_mdp(
        np.random.default_rng(seed), S, A, gamma, masked, terminal),
    st.integers(0, 2**32 - 1), st.integers(1, 8), st.integers(1, 4),
    st.floats(0.0, 0.95), st.booleans(), st.booleans())


@H
@given(mdp=mdps, seed=st.integers(0, 2**32 - 1))
def test_exact_and_iterative_evaluation_agree(mdp, seed):
    pi = _random_policy(np.random.default_rng(seed), mdp)
    exact = policy_evaluation(mdp, pi)
    tol = 1e-6
    for inplace in (False, True):
        it = policy_evaluation(mdp, pi, method="iterative", tol=tol, inplace=inplace)
        assert np.max(np.abs(it.V - exact.V)) <= tol + 1e-12
        assert it.bound <= tol
    # Bellman expectation equation at the exact solution
    Q = q_from_v(mdp, exact.V)
    np.testing.assert_allclose(np.where(mdp.action_mask, Q, 0).__mul__(pi).sum(1)
                               * ~mdp.terminal, exact.V, atol=1e-9)


@H
@given(mdp=mdps)
def test_value_and_policy_iteration_agree(mdp):
    tol = 1e-7
    vi = value_iteration(mdp, tol=tol)
    pi = policy_iteration(mdp)
    mpi = modified_policy_iteration(mdp, tol=tol)
    assert vi.converged and pi.converged and mpi.converged
    assert np.max(np.abs(vi.V - pi.V)) <= tol + 1e-9
    assert np.max(np.abs(mpi.V - pi.V)) <= tol + 1e-9
    # the residual at the returned V is within its bound: ||TV - V|| <= (1 + gamma) tol
    assert bellman_residual(mdp, vi.V) <= (1 + mdp.gamma) * tol + 1e-12
    assert vi.residual == pytest.approx(bellman_residual(mdp, vi.V), abs=1e-12)
    # optimal advantage: max_a A*(s,a) = 0, and no unavailable action is chosen
    np.testing.assert_allclose(pi.A.max(axis=1), 0.0, atol=1e-8)
    assert not vi.policy[~mdp.action_mask].any()


@H
@given(mdp=mdps, seed=st.integers(0, 2**32 - 1))
def test_optimal_value_dominates_every_policy(mdp, seed):
    star = policy_iteration(mdp).V
    pi = _random_policy(np.random.default_rng(seed), mdp)
    assert (star >= policy_evaluation(mdp, pi).V - 1e-9).all()


@H
@given(mdp=mdps)
def test_policies_never_use_unavailable_actions(mdp):
    Q = value_iteration(mdp).Q
    for pi in (greedy_policy(Q), softmax_policy(Q, 0.7), epsilon_greedy_policy(Q, 0.4)):
        assert not pi[~mdp.q_mask].any()
        np.testing.assert_allclose(pi.sum(axis=1), 1.0)


@H
@given(seed=st.integers(0, 2**32 - 1), S=st.integers(1, 6), A=st.integers(2, 5))
def test_softmax_tends_to_greedy(seed, S, A):
    rng = np.random.default_rng(seed)
    Q = rng.permuted(np.tile(np.arange(A, dtype=float), (S, 1)), axis=1)  # gaps >= 1
    g = greedy_policy(Q)
    dist = [np.abs(softmax_policy(Q, t) - g).sum(axis=1).max() for t in (2.0, 0.5, 0.1, 0.01)]
    assert all(a > b for a, b in zip(dist, dist[1:], strict=False))
    assert dist[-1] <= 2 * (A - 1) * np.exp(-1 / 0.01)


@H
@given(mdp=mdps)
def test_value_iteration_bound_holds_without_extrapolation(mdp):
    ref = policy_iteration(mdp).V
    for extrapolate in (True, False):
        res = value_iteration(mdp, tol=1e-5, extrapolate=extrapolate)
        assert np.max(np.abs(res.V - ref)) <= res.bound + 1e-12 <= 1e-5 + 1e-12


def test_episodic_random_mdp_gamma_one():
    rng = np.random.default_rng(5)
    mdp = _random_mdp(rng, 6, 3, 1.0, terminal=True)
    vi, pi = value_iteration(mdp, tol=1e-10), policy_iteration(mdp)
    np.testing.assert_allclose(vi.V, pi.V, atol=1e-7)
    assert vi.V[0] == 0.0


def test_sparse_stacked_input_solves_like_dense():
    rng = np.random.default_rng(1)
    dense = _random_mdp(rng, 7, 3, 0.8)
    stacked = TabularMDP(sp.csr_matrix(dense.P), dense.R, 0.8)
    np.testing.assert_allclose(value_iteration(stacked).V, value_iteration(dense).V)


def test_span_bound_not_used_when_rows_are_only_nearly_stochastic():
    """Rows off by 9e-9 (accepted by the model) break T(V + c) = T V + gamma c; the span
    bound would then be off by ~650x tol here, so value iteration must use the sup norm."""
    from rlfoundations.mdp import TabularMDP, policy_iteration, value_iteration

    e = 9e-9
    P = np.array([[[0.5, 0.5 - e], [0.3, 0.7]], [[1 - e, 0.0], [0.0, 1.0]]])
    R = np.array([[1000.0, 990.0], [1001.0, 0.0]])
    mdp = TabularMDP(P, R, 0.999)
    assert mdp.row_sum_error == pytest.approx(9e-9, rel=1e-3)
    res = value_iteration(mdp, tol=1e-6)
    exact = policy_iteration(mdp).V
    # within the bound, up to float rounding at |V| ~ 1e6 (about 1e-6 relative to 1e12)
    assert np.abs(res.V - exact).max() <= res.bound + 1e-12 * np.abs(exact).max()
