"""The readable tabular core: the textbook loop as the oracle of the fast solver,
one stopping rule, the public scipy fallback, and the snags of building MDPs from arrays."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings

from rlfoundations.mdp import (
    TabularMDP,
    exact_policy_gradient,
    examples,
    from_dict,
    policy_evaluation,
    policy_iteration,
    sampled_gradients,
    to_dict,
    value_iteration,
)
from rlfoundations.mdp import kernel as kernel_module
from rlfoundations.mdp.kernel import SweepOperator
from rlfoundations.mdp.solvers import stopping_rule, value_iteration_reference
from tests.test_mdp_solvers import mdps


@settings(max_examples=60, deadline=None)
@given(mdp=mdps)
def test_fast_value_iteration_matches_the_textbook_loop(mdp):
    if mdp.gamma == 0.0:
        mdp = mdp.with_gamma(0.5)
    ref = value_iteration_reference(mdp, tol=1e-10)
    fast = value_iteration(mdp, tol=1e-9)
    np.testing.assert_allclose(fast.V, ref, atol=2e-9)


@pytest.mark.parametrize("build", [examples.gridworld, examples.small_gridworld,
                                   examples.three_state])
def test_value_iteration_matches_the_textbook_loop_on_the_examples(build):
    mdp = build()
    np.testing.assert_allclose(value_iteration(mdp, tol=1e-10).V,
                               value_iteration_reference(mdp, tol=1e-11), atol=1e-9)


def test_stopping_rule_hand_worked():
    """d = T V - V = (0.1, 0.3), gamma 0.5: c = 1, span at V: (0.3 - 0.1) / (2 * 0.5) = 0.2,
    shift (0.3 + 0.1) / 1 = 0.4; span at T V: c * 0.2 / 2 = 0.1, shift 0.2; sup: 0.3."""
    d = np.array([0.1, 0.3])
    assert stopping_rule(d, 0.5, 0.25, span=True) == (True, True, pytest.approx(0.4),
                                                      pytest.approx(0.2))
    assert stopping_rule(d, 0.5, 0.15, span=True) == (True, False, pytest.approx(0.2),
                                                      pytest.approx(0.1))
    assert stopping_rule(d, 0.5, 0.05, span=True).done is False
    assert stopping_rule(d, 0.5, 0.3, span=False) == (True, False, 0.0, pytest.approx(0.3))
    assert stopping_rule(d, 0.5, 0.29, span=False).done is False
    at_one = stopping_rule(d, 1.0, 0.3, span=True)
    assert at_one.done and at_one.bound == np.inf


def _natural_gamblers(p=0.4, goal=100) -> TabularMDP:
    """Sutton and Barto's gambler, built as a user porting the book would: stakes
    0..min(s, goal - s), capital 0 and goal as zero-reward self-loops, nothing marked
    terminal, reward p for a winning bet that reaches the goal."""
    S, A = goal + 1, goal // 2 + 1
    P, R = np.zeros((A, S, S)), np.zeros((S, A))
    mask = np.zeros((S, A), dtype=bool)
    for s in range(S):
        for a in range(min(s, goal - s) + 1):
            mask[s, a] = True
            if s in (0, goal):
                P[a, s, s] = 1.0
                continue
            P[a, s, s + a] += p
            P[a, s, s - a] += 1.0 - p
            R[s, a] = p * (s + a == goal)
    return TabularMDP(P, R, 1.0, action_mask=mask)


def test_gamblers_built_the_natural_way_solves_at_gamma_one():
    mdp = _natural_gamblers()
    assert np.flatnonzero(mdp.absorbing).tolist() == [0, 100]
    V = value_iteration(mdp, tol=1e-12).V
    np.testing.assert_allclose(V[[25, 50, 75]], [0.16, 0.4, 0.64], atol=1e-9)
    np.testing.assert_allclose(V, value_iteration(examples.gamblers(), tol=1e-12).V,
                               atol=1e-9)


def test_kernel_public_fallback_matches_the_private_scipy_path(monkeypatch):
    """scipy's private csr_matvec / coo_tocsr are isolated in mdp/kernel.py; its public
    fallbacks run here on every test run and must give the same products."""
    rng = np.random.default_rng(0)
    mdp = examples.gridworld()
    x = rng.normal(size=mdp.S)
    init = rng.normal(size=mdp.P.shape[0])
    fast = [SweepOperator(mdp.P, threads=t, block_bytes=8 * 8, blocked=b).matvec(x, init=init)
            for t in (1, 3) for b in (False, True)]
    monkeypatch.setattr(kernel_module, "_csr_matvec", None)
    monkeypatch.setattr(kernel_module, "_coo_tocsr", None)
    slow = [SweepOperator(mdp.P, threads=t, block_bytes=8 * 8, blocked=b).matvec(x, init=init)
            for t in (1, 3) for b in (False, True)]
    want = init + mdp.P @ x
    for y in fast + slow:
        np.testing.assert_allclose(y, want, rtol=1e-12, atol=1e-12)
    V_public = value_iteration(examples.gridworld(), tol=1e-10).V
    monkeypatch.undo()
    np.testing.assert_allclose(V_public, value_iteration(examples.gridworld(), tol=1e-10).V,
                               atol=1e-12)


# -------------------------------------------------------- building from raw arrays
def test_a_round_off_negative_probability_is_read_as_zero():
    P = np.array([[[0.3, 0.7, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]])
    P[0, 0, 2] = 1.0 - (0.3 + 0.7)  # 0.0 here; make it a genuine round-off below
    P[0, 0, 2] = -2.2e-16
    mdp = TabularMDP(P, np.zeros((3, 1)), 0.9)
    assert mdp.P.data.min() >= 0.0 and mdp.P.nnz == 4
    P[0, 0, 2] = -1e-3
    P[0, 0, 0] = 0.301
    with pytest.raises(ValueError, match=r"negative probability -0.001 at s'=2"):
        TabularMDP(P, np.zeros((3, 1)), 0.9)


def test_a_float_policy_of_shape_s_names_the_dtype():
    mdp = examples.three_state()
    with pytest.raises(TypeError, match=r"must hold integer actions; got dtype float64"):
        policy_evaluation(mdp, np.array([1.0, 1.0, 1.0]))
    assert policy_evaluation(mdp, np.array([1, 1, 1])).V[2] == pytest.approx(20.0)


def _leaky(missing_mass="terminates") -> TabularMDP:
    """One state, one action, reward 1, stays with probability 0.5 (else the episode ends):
    V = 1 + gamma 0.5 V, so V = 2 at gamma = 1 and 1 / 0.55 at gamma = 0.9."""
    return TabularMDP(np.array([[[0.5]]]), np.array([[1.0]]), 1.0, missing_mass=missing_mass)


def test_missing_mass_is_refused_by_default_with_a_hint():
    with pytest.raises(ValueError, match="sums to 0.5, not 1.*missing_mass='terminates'"):
        _leaky("error")
    with pytest.raises(ValueError, match="missing_mass must be"):
        _leaky("maybe")


@pytest.mark.parametrize("gamma, V", [(1.0, 2.0), (0.9, 1 / 0.55)])
def test_missing_mass_terminates_with_value_zero(gamma, V):
    mdp = _leaky().with_gamma(gamma)
    assert mdp.leaks.tolist() == [True]
    for result in (value_iteration(mdp, tol=1e-12), policy_iteration(mdp),
                   policy_evaluation(mdp, np.ones((1, 1))),
                   policy_evaluation(mdp, np.ones((1, 1)), method="iterative", tol=1e-12)):
        assert result.V[0] == pytest.approx(V, abs=1e-9), result.method


def test_missing_mass_round_trips_through_json_and_ends_sampled_episodes():
    mdp = _leaky().with_gamma(0.9)
    back = from_dict(json.loads(json.dumps(to_dict(mdp))))
    assert back.missing_mass == "terminates"
    # two actions so that the softmax policy has a gradient; the sampler must end episodes
    # with the missing probability, or the sampled gradient is biased
    P = np.array([[[0.5]], [[0.8]]])
    mdp2 = TabularMDP(P, np.array([[1.0, 0.5]]), 0.9, missing_mass="terminates")
    theta = np.array([[0.3, -0.2]])
    _, exact = exact_policy_gradient(mdp2, theta)
    g = sampled_gradients(mdp2, theta, 40_000, 200, "discounted", seed=1)
    mean, se = g.mean(0), g.std(0) / np.sqrt(len(g))
    assert np.all(np.abs(mean - exact) < 4 * se + 1e-9), (mean, exact, se)
