"""TabularMDP: input layouts, reductions, and every validation error's message."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from rlfoundations.mdp import TabularMDP, policy_evaluation, value_iteration
from rlfoundations.mdp.examples import three_state
from rlfoundations.mdp.kernel import SweepOperator


def _P():
    return three_state().dense_P()


def _R():
    return np.array([[0.5, 0.0], [0.0, 0.0], [1.0, 2.0]])


# ---------------------------------------------------------------- layouts
def test_dense_list_and_stacked_layouts_agree():
    P = _P()
    dense = TabularMDP(P, _R(), 0.9)
    lst = TabularMDP([sp.csr_matrix(P[a]) for a in range(2)], _R(), 0.9)
    stacked = TabularMDP(sp.csr_matrix(P.transpose(1, 0, 2).reshape(6, 3)), _R(), 0.9)
    for m in (lst, stacked):
        assert (m.S, m.A) == (3, 2)
        np.testing.assert_array_equal(m.P.toarray(), dense.P.toarray())
        np.testing.assert_array_equal(m.dense_P(), P)
    # row s*A + a holds P(.|s,a)
    np.testing.assert_array_equal(dense.P.toarray()[1 * 2 + 1], P[1, 1])


def test_next_state_rewards_are_reduced_to_expected_rewards():
    P = _P()
    R3 = np.zeros((2, 3, 3))
    R3[1, 0, 1] = 10.0  # s0 --right--> s1 pays 10, with probability 0.8
    R3[0, 2, 2] = -4.0  # s2 --left--> s2 pays -4, with probability 0.5
    m = TabularMDP(P, R3, 0.9)
    expected = np.zeros((3, 2))
    expected[0, 1], expected[2, 0] = 8.0, -2.0
    np.testing.assert_allclose(m.R, expected)
    sparse_R3 = [sp.csr_matrix(R3[a]) for a in range(2)]
    np.testing.assert_allclose(TabularMDP(P, sparse_R3, 0.9).R, expected)
    np.testing.assert_allclose(TabularMDP(P, np.array([1.0, 2.0, 3.0]), 0.9).R[:, 1], [1, 2, 3])


def test_with_gamma_copies_and_validates():
    m = three_state()
    m2 = m.with_gamma(0.5)
    assert (m.gamma, m2.gamma) == (0.9, 0.5)
    with pytest.raises(ValueError, match=r"gamma must be in \[0, 1\], got 1.5"):
        m.with_gamma(1.5)


def test_sweep_operator_blocks_and_threads_match_scipy():
    rng = np.random.default_rng(0)
    P = sp.random(600, 150, density=0.05, random_state=1, format="csr")
    x = rng.standard_normal(150)
    for kwargs in ({}, {"threads": 2}, {"threads": 3, "block_bytes": 8 * 16, "blocked": True}):
        op = SweepOperator(P, **kwargs)
        np.testing.assert_allclose(op.matvec(x), P @ x, atol=1e-12)
    assert SweepOperator(P, threads=3, block_bytes=8 * 16, blocked=True).nblocks == 10
    auto = SweepOperator(P, block_bytes=8 * 16)
    for _ in range(SweepOperator.AUTO_BLOCK_AFTER):
        auto.matvec(x)
    assert auto.nblocks == 1  # short solves never pay for the blocked copy
    np.testing.assert_allclose(auto.matvec(x), P @ x, atol=1e-12)
    assert auto.nblocks == 10


# -------------------------------------------------------------- validation
@pytest.mark.parametrize("gamma, pattern", [
    (1.5, r"gamma must be in \[0, 1\], got 1.5"),
    (-0.1, r"gamma must be in \[0, 1\], got -0.1"),
    (float("nan"), r"gamma must be in \[0, 1\], got nan"),
])
def test_gamma_range(gamma, pattern):
    with pytest.raises(ValueError, match=pattern):
        TabularMDP(_P(), _R(), gamma)


def test_gamma_type():
    with pytest.raises(TypeError, match="gamma must be a number in"):
        TabularMDP(_P(), _R(), "high")


def test_P_shape_errors():
    with pytest.raises(ValueError, match=r"P must have shape \(A, S, S\); got \(3, 3\)"):
        TabularMDP(np.eye(3), _R(), 0.9)
    with pytest.raises(ValueError, match=r"P\[1\] has shape \(3, 2\); every P\[a\] must be"):
        TabularMDP([sp.eye(3, format="csr"), sp.csr_matrix((3, 2))], _R(), 0.9)
    with pytest.raises(ValueError, match=r"single sparse P must have shape \(S\*A, S\)"):
        TabularMDP(sp.csr_matrix((7, 3)), _R(), 0.9)
    with pytest.raises(TypeError, match="P must be an array of shape"):
        TabularMDP([[["a"]]], _R(), 0.9)


def test_P_non_finite_names_state_and_action():
    P = _P()
    P[1, 2, 0] = np.nan
    with pytest.raises(ValueError, match=r"P\(.\|s=2, a=1\) has a non-finite probability nan "
                                         r"at s'=0"):
        TabularMDP(P, _R(), 0.9)


def test_P_negative_names_state_action_and_next_state():
    P = _P()
    P[0, 1, 0], P[0, 1, 1] = -0.5, 1.5
    with pytest.raises(ValueError, match=r"P\(.\|s=1, a=0\) has a negative probability -0.5 "
                                         r"at s'=0"):
        TabularMDP(P, _R(), 0.9)


def test_P_row_sum_names_row_with_labels():
    P = _P()
    P[1, 0, 1] = 0.7
    with pytest.raises(ValueError, match=r"P\(.\|s=0 \('x'\), a=1 \('go'\)\) sums to 0.9, not 1 "
                                         r"\(tolerance 1e-08\)"):
        TabularMDP(P, _R(), 0.9, state_names="xyz", action_names=("stop", "go"))


def test_P_row_sum_tolerance_is_1e_8():
    P = _P()
    P[1, 0, 1] += 5e-9
    TabularMDP(P, _R(), 0.9)  # within tolerance
    P[1, 0, 1] += 1e-8
    with pytest.raises(ValueError, match="sums to 1.000000015, not 1"):
        TabularMDP(P, _R(), 0.9)


def test_zero_rows_allowed_only_where_ignored():
    P = _P()
    P[1, 2] = 0.0
    with pytest.raises(ValueError, match=r"P\(.\|s=2, a=1\) sums to 0, not 1 \(tolerance "
                                         r"1e-08\); an all-zero row is allowed only for a "):
        TabularMDP(P, _R(), 0.9)
    assert TabularMDP(P, _R(), 0.9, terminal=[2]).terminal.tolist() == [False, False, True]
    mask = np.ones((3, 2), bool)
    mask[2, 1] = False
    assert TabularMDP(P, _R(), 0.9, action_mask=mask).has_mask


def test_R_errors():
    with pytest.raises(ValueError, match=r"R must have shape \(S, A\) = \(3, 2\), \(A, S, S\) = "
                                         r"\(2, 3, 3\) or \(S,\) = \(3,\); got \(2, 3\)"):
        TabularMDP(_P(), np.zeros((2, 3)), 0.9)
    R = _R()
    R[2, 1] = np.inf
    with pytest.raises(ValueError, match=r"R\(s=2, a=1\) = inf is not finite"):
        TabularMDP(_P(), R, 0.9)
    R3 = np.zeros((2, 3, 3))
    R3[1, 0, 2] = np.nan
    with pytest.raises(ValueError, match=r"R\(s'=2\|s=0, a=1\) is not finite"):
        TabularMDP(_P(), R3, 0.9)
    with pytest.raises(ValueError, match=r"R\[0\] has shape \(2, 2\); expected \(S, S\)"):
        TabularMDP(_P(), [sp.csr_matrix((2, 2)), sp.csr_matrix((3, 3))], 0.9)
    with pytest.raises(ValueError, match="needs A=2 entries, got 1"):
        TabularMDP(_P(), [sp.csr_matrix((3, 3))], 0.9)
    with pytest.raises(TypeError, match=r"R must be an array of shape \(S, A\)"):
        TabularMDP(_P(), [["a", "b"]] * 3, 0.9)


def test_initial_errors():
    with pytest.raises(ValueError, match=r"initial must have shape \(S,\) = \(3,\); got \(2,\)"):
        TabularMDP(_P(), _R(), 0.9, initial=[0.5, 0.5])
    with pytest.raises(ValueError, match=r"initial probability -0.5 at s=1 must be finite"):
        TabularMDP(_P(), _R(), 0.9, initial=[1.0, -0.5, 0.5])
    with pytest.raises(ValueError, match="initial sums to 0.9, not 1"):
        TabularMDP(_P(), _R(), 0.9, initial=[0.3, 0.3, 0.3])
    np.testing.assert_allclose(TabularMDP(_P(), _R(), 0.9).initial, [1 / 3] * 3)


def test_name_errors():
    with pytest.raises(ValueError, match="state_names has 2 entries; expected S=3"):
        TabularMDP(_P(), _R(), 0.9, state_names=["a", "b"])
    with pytest.raises(ValueError, match="action_names has 3 entries; expected A=2"):
        TabularMDP(_P(), _R(), 0.9, action_names=["a", "b", "c"])
    with pytest.raises(ValueError, match="state_names must be unique; 'a' appears more than"):
        TabularMDP(_P(), _R(), 0.9, state_names=["a", "b", "a"])


def test_terminal_errors():
    with pytest.raises(ValueError, match=r"terminal state 3 is out of range 0..2"):
        TabularMDP(_P(), _R(), 0.9, terminal=[3])
    with pytest.raises(ValueError, match=r"terminal as a boolean mask must have shape \(S,\)"):
        TabularMDP(_P(), _R(), 0.9, terminal=np.array([True, False]))
    with pytest.raises(TypeError, match="terminal must be a boolean mask"):
        TabularMDP(_P(), _R(), 0.9, terminal=[0.5])


def test_action_mask_errors():
    with pytest.raises(ValueError, match=r"action_mask must have shape \(S, A\) = \(3, 2\); got "
                                         r"\(2, 3\)"):
        TabularMDP(_P(), _R(), 0.9, action_mask=np.ones((2, 3), bool))
    mask = np.ones((3, 2), bool)
    mask[1] = False
    with pytest.raises(ValueError, match="action_mask leaves s=1 without an available action"):
        TabularMDP(_P(), _R(), 0.9, action_mask=mask)
    with pytest.raises(ValueError, match="action_mask must be boolean"):
        TabularMDP(_P(), _R(), 0.9, action_mask=np.full((3, 2), 2))


def test_grid_error():
    with pytest.raises(ValueError, match=r"grid must be \(rows, cols\) with rows\*cols <= S=3"):
        TabularMDP(_P(), _R(), 0.9, grid=(2, 2))


def test_dense_P_refuses_huge_models():
    S = 4000
    P = sp.csr_matrix((np.ones(S * 4), np.arange(S * 4) % S, np.arange(S * 4 + 1)),
                      shape=(S * 4, S))
    with pytest.raises(ValueError, match="dense_P would need"):
        TabularMDP(P, np.zeros((S, 4)), 0.9).dense_P()


# ------------------------------------------------------------- policies
def test_policy_validation_messages():
    m = three_state()
    with pytest.raises(ValueError, match=r"policy must have shape \(S, A\) = \(3, 2\)"):
        policy_evaluation(m, np.ones((2, 2)) / 2)
    bad = np.full((3, 2), 0.5)
    bad[1] = [1.5, -0.5]
    with pytest.raises(ValueError, match=r"policy pi\(a=1 \('right'\)\|s=1 \('s1'\)\) = -0.5 "
                                         "is negative"):
        policy_evaluation(m, bad)
    bad[1] = [0.5, 0.4]
    with pytest.raises(ValueError, match=r"policy pi\(.\|s=1 \('s1'\)\) sums to 0.9, not 1"):
        policy_evaluation(m, bad)
    bad[1] = [np.nan, 0.5]
    with pytest.raises(ValueError, match=r"policy pi\(a=0 \('left'\)\|s=1 \('s1'\)\) is not"):
        policy_evaluation(m, bad)
    with pytest.raises(ValueError, match=r"policy action 2 at s=0 \('s0'\) is not in 0..1"):
        policy_evaluation(m, np.array([2, 0, 0]))


def test_policy_on_unavailable_action_is_rejected():
    mask = np.ones((3, 2), bool)
    mask[0, 0] = False
    m = TabularMDP(_P(), _R(), 0.9, action_mask=mask)
    with pytest.raises(ValueError, match=r"policy puts probability 0.5 on unavailable a=0 in "
                                         "s=0"):
        policy_evaluation(m, np.full((3, 2), 0.5))
    res = value_iteration(m)
    assert res.Q[0, 0] == -np.inf and res.policy[0, 0] == 0.0


def test_deterministic_policy_as_integers():
    m = three_state()
    a = policy_evaluation(m, np.array([1, 1, 1])).V
    b = policy_evaluation(m, np.tile([0.0, 1.0], (3, 1))).V
    np.testing.assert_allclose(a, b)
    np.testing.assert_allclose(a, [15.41939322, 17.56097561, 20.0], atol=1e-7)
