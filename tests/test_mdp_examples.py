"""Built-in examples, the Gymnasium toy-text bridge and the example registry."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from rlfoundations.mdp import examples as ex
from rlfoundations.mdp import policy_evaluation, policy_iteration, uniform_policy, value_iteration


def test_frozenlake_4x4_optimal_value_of_start():
    m = ex.from_gymnasium(gym.make("FrozenLake-v1"), 0.99)
    assert (m.S, m.A) == (17, 4) and m.terminal[16] and m.grid == (4, 4)
    V = value_iteration(m, tol=1e-8).V
    assert V[0] == pytest.approx(0.5420, abs=5e-4)
    assert V[16] == 0.0 and V[5] == 0.0  # "done" state and a hole
    np.testing.assert_allclose(m.initial[:16], np.eye(16)[0])


def test_frozenlake_8x8_solvers_agree():
    m = ex.make("frozenlake8x8")
    assert m.S == 65
    np.testing.assert_allclose(value_iteration(m, tol=1e-8).V, policy_iteration(m).V, atol=1e-8)


def test_taxi_dropoff_does_not_bootstrap():
    m = ex.from_gymnasium("Taxi-v4", 0.99)
    table = gym.make("Taxi-v4").unwrapped.P
    s, a = 16, 5  # a successful drop-off: (1.0, 0, 20, True)
    assert table[s][a][0][2:] == (20, True)
    Q = value_iteration(m, tol=1e-8).Q
    assert Q[s, a] == pytest.approx(20.0, abs=1e-12)  # not 20 + 0.99 V(0)
    assert value_iteration(m).V[0] != 0.0  # state 0's own table is not absorbing


def test_cliffwalking_optimal_path_value():
    m = ex.make("cliffwalking")
    V = value_iteration(m, tol=1e-10).V
    # 13 steps of -1 from the start (3, 0) along the cliff edge
    assert V[36] == pytest.approx(-(1 - 0.99**13) / 0.01, abs=1e-8)
    assert m.grid == (4, 12)


def test_gridworld_structure():
    g = ex.gridworld()
    assert (g.S, g.A, g.gamma) == (25, 4, 0.9)
    P = g.dense_P()
    assert P[2, 1, 21] == 1.0 and g.R[1].tolist() == [10.0] * 4  # A -> A'
    assert P[0, 3, 13] == 1.0 and g.R[3].tolist() == [5.0] * 4  # B -> B'
    assert g.R[0].tolist() == [-1.0, 0.0, 0.0, -1.0]  # corner: north and west bump


def test_gamblers_mask_and_errors():
    g = ex.gamblers(p_heads=0.25, goal=10)
    assert (g.S, g.A) == (11, 6)
    assert g.action_mask[3].tolist() == [True] * 4 + [False] * 2
    res = value_iteration(g, tol=1e-12)
    assert res.V[5] == pytest.approx(0.25, abs=1e-9)  # bet everything once
    pe = policy_evaluation(g, uniform_policy(g.action_mask))
    assert np.isfinite(pe.V).all() and pe.V[10] == 0.0
    with pytest.raises(ValueError, match=r"p_heads must be in \(0, 1\), got 1.0"):
        ex.gamblers(p_heads=1.0)
    with pytest.raises(ValueError, match="goal must be an integer >= 2, got 1"):
        ex.gamblers(goal=1)


def test_from_gymnasium_without_table():
    with pytest.raises(TypeError, match="CartPoleEnv has no toy-text transition table"):
        ex.from_gymnasium(gym.make("CartPole-v1"), 0.99)


def test_make_unknown_name():
    with pytest.raises(ValueError, match="unknown MDP 'grid'; built-in MDPs: three-state"):
        ex.make("grid")


def test_registry_sizes_match():
    for name, e in ex.EXAMPLES.items():
        m = ex.make(name)
        assert (m.S, m.A, m.gamma) == (e.states, e.actions, e.gamma), name
