import numpy as np
import pytest
import torch

from rlfoundations.advantages import discounted_cumsum, gae, normalize


def lesson_returns(rewards, gamma):
    """The lesson's loop: G = r + gamma G, backwards, inserted at the front."""
    returns, G = [], 0.0
    for r in reversed(rewards):
        G = r + gamma * G
        returns.insert(0, G)
    return np.array(returns)


def returns_of(r, term, trunc, gamma, next_values=None):
    """Monte Carlo returns through GAE: lambda = 1 and V = 0 give G_t (bootstrapped from
    ``next_values`` at truncation, and at the end of the batch)."""
    zeros = np.zeros(r.shape)
    return gae(r, zeros, zeros if next_values is None else next_values, term, trunc, gamma,
               1.0)[1]


def test_discounted_returns_hand_worked():
    # r = 1, 2, 3 with gamma 0.5: G_2 = 3, G_1 = 2 + 1.5 = 3.5, G_0 = 1 + 1.75 = 2.75
    r = np.array([[1.0], [2.0], [3.0]])
    term = np.array([[False], [False], [True]])
    np.testing.assert_allclose(returns_of(r, term, np.zeros_like(term), 0.5)[:, 0],
                               [2.75, 3.5, 3.0])
    np.testing.assert_allclose(discounted_cumsum(r, 0.5)[:, 0], [2.75, 3.5, 3.0])


def test_returns_restart_at_episode_boundaries():
    # one env, two episodes back to back: (1, 1 | done) then (1, 1, 1 | cut, V = 0)
    r = np.ones((5, 1))
    term = np.array([False, True, False, False, False])[:, None]
    np.testing.assert_allclose(returns_of(r, term, np.zeros_like(term), 0.9)[:, 0],
                               [1.9, 1.0, 2.71, 1.9, 1.0])


def test_cumsum_matches_lesson_loop_per_column():
    rng = np.random.default_rng(0)
    r = rng.normal(size=(50, 4))
    lengths = [50, 10, 1, 33]
    for i, n in enumerate(lengths):
        r[n:, i] = 0.0
    G = discounted_cumsum(r, 0.99)
    for i, n in enumerate(lengths):
        np.testing.assert_allclose(G[:n, i], lesson_returns(r[:n, i], 0.99), rtol=1e-12)


def test_truncation_bootstraps_with_final_value():
    # three steps of reward 1, truncated; V(final) = 10; gamma 0.5
    r = np.ones((3, 1))
    trunc = np.array([False, False, True])[:, None]
    next_v = np.array([0.0, 0.0, 10.0])[:, None]
    G = returns_of(r, np.zeros_like(trunc), trunc, 0.5, next_v)
    # G_2 = 1 + 0.5 * 10 = 6, G_1 = 1 + 3 = 4, G_0 = 1 + 2 = 3
    np.testing.assert_allclose(G[:, 0], [3.0, 4.0, 6.0])
    # the same episode terminated instead: no bootstrap
    np.testing.assert_allclose(returns_of(r, trunc, np.zeros_like(trunc), 0.5, next_v)[:, 0],
                               [1.75, 1.5, 1.0])
    # terminated and truncated on the same step (CartPole failing at step 500): terminal
    np.testing.assert_allclose(returns_of(r, trunc, trunc, 0.5, next_v)[:, 0],
                               [1.75, 1.5, 1.0])


def test_gae_hand_computed():
    # gamma 0.5, lambda 0.5, r = (1, 1), V(s0) = 1, V(s1) = 2, V(s2) = 4 (rollout cut, no done)
    r = np.array([[1.0], [1.0]])
    values = np.array([[1.0], [2.0]])
    next_values = np.array([[2.0], [4.0]])
    no = np.zeros((2, 1), dtype=bool)
    adv, ret = gae(r, values, next_values, no, no, 0.5, 0.5)
    # delta_1 = 1 + 0.5*4 - 2 = 1; delta_0 = 1 + 0.5*2 - 1 = 1; A_0 = 1 + 0.25 * 1 = 1.25
    np.testing.assert_allclose(adv[:, 0], [1.25, 1.0])
    np.testing.assert_allclose(ret[:, 0], [2.25, 3.0])


def test_gae_lambda_one_is_lesson_return_minus_value():
    rng = np.random.default_rng(1)
    T = 20
    r = rng.normal(size=(T, 1))
    v = rng.normal(size=(T + 1, 1))
    term = np.zeros((T, 1), dtype=bool)
    term[-1] = True
    adv, _ = gae(r, v[:-1], v[1:], term, np.zeros_like(term), 0.97, 1.0)
    np.testing.assert_allclose(adv[:, 0], lesson_returns(r[:, 0], 0.97) - v[:-1, 0], rtol=1e-10)


def test_gae_lambda_zero_is_td_residual():
    rng = np.random.default_rng(2)
    r = rng.normal(size=(6, 3))
    v = rng.normal(size=(7, 3))
    term = rng.random((6, 3)) < 0.3
    adv, _ = gae(r, v[:-1], v[1:], term, np.zeros_like(term), 0.9, 0.0)
    np.testing.assert_allclose(adv, r + 0.9 * v[1:] * (1 - term) - v[:-1])


def test_gae_truncation_bootstraps_but_stops_the_trace():
    # episode truncated at step 0, a new one starts at step 1: A_0 must not see step 1
    r = np.array([[1.0], [100.0]])
    values = np.array([[0.0], [0.0]])
    next_values = np.array([[5.0], [0.0]])
    trunc = np.array([[True], [False]])
    adv, _ = gae(r, values, next_values, np.zeros_like(trunc), trunc, 0.9, 0.95)
    assert adv[0, 0] == pytest.approx(1.0 + 0.9 * 5.0)


@pytest.mark.parametrize("layout", ["episodic", "carried", "segments", "one env"])
def test_discounted_cumsum_is_the_recursion_in_every_rollout_layout(layout):
    """The vectorized loop against the recursion written out per column in Python floats,
    bit for bit: the episodic layout (nothing after a column's first done), many episodes
    carried across the batch, a few ends within a long batch (some columns without any),
    and one env with one end (a robot's rollout)."""
    rng = np.random.default_rng(0)
    T, N = {"segments": (200, 5), "one env": (512, 1)}.get(layout, (40, 6))
    x = rng.normal(size=(T, N))
    done = rng.random((T, N)) < 0.1
    if layout == "episodic":
        ends = rng.integers(1, T, size=N)
        done = np.arange(T)[:, None] == ends[None, :] - 1
        x = np.where(np.arange(T)[:, None] < ends[None, :], x, 0.0)
    elif layout == "segments":
        done = np.zeros((T, N), dtype=bool)
        done[[3, 50, 51, 120], [0, 0, 2, 3]] = True
        done[T - 1, 4] = True  # at the last step: no reset inside the batch
    elif layout == "one env":
        done = np.zeros((T, N), dtype=bool)
        done[300, 0] = True
    expected = np.zeros((T, N))
    for j in range(N):
        acc = 0.0
        for t in range(T - 1, -1, -1):
            acc = float(x[t, j]) + 0.9 * (0.0 if done[t, j] else 1.0) * acc
            expected[t, j] = acc
    got = discounted_cumsum(x, 0.9, done)
    np.testing.assert_array_equal(got, expected)
    if layout != "episodic":  # resets matter here: ignoring them gives another answer
        assert not np.allclose(got, discounted_cumsum(x, 0.9))


def test_gae_with_lambda_one_and_no_value_is_the_lessons_return():
    rewards = np.array([[1.0], [2.0], [3.0], [0.0]])
    term = np.array([[False], [False], [True], [False]])
    zeros = np.zeros((4, 1))
    adv, returns = gae(rewards, zeros, zeros, term, np.zeros_like(term), 0.5, 1.0)
    G = [1 + 0.5 * 2 + 0.25 * 3, 2 + 0.5 * 3, 3.0]
    np.testing.assert_allclose(adv[:3, 0], G)
    np.testing.assert_allclose(returns[:3, 0], G)


def test_normalize_matches_lesson_torch_formula():
    t = torch.tensor([1.0, 2.0, 4.0, 8.0])
    torch.testing.assert_close(normalize(t), (t - t.mean()) / (t.std() + 1e-8))
    out = normalize(torch.tensor([3.0, 5.0, 10.0]))
    assert out.mean().item() == pytest.approx(0.0, abs=1e-6)
    assert out.std().item() == pytest.approx(1.0, abs=1e-6)
    torch.testing.assert_close(normalize(torch.tensor([7.0])), torch.tensor([0.0]))
