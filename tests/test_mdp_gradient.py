import numpy as np
import pytest

from rlfoundations.mdp import examples
from rlfoundations.mdp.gradient import (
    estimator_report,
    exact_policy_gradient,
    sampled_gradients,
    softmax_from_logits,
)


def finite_differences(mdp, theta, eps=1e-6):
    fd = np.zeros_like(theta)
    for idx in np.ndindex(theta.shape):
        e = np.zeros_like(theta)
        e[idx] = eps
        fd[idx] = (exact_policy_gradient(mdp, theta + e)[0]
                   - exact_policy_gradient(mdp, theta - e)[0]) / (2 * eps)
    return fd


@pytest.mark.parametrize("make", [examples.three_state, examples.small_gridworld,
                                  lambda: examples.gamblers(goal=8)])
def test_exact_gradient_matches_finite_differences(make):
    mdp = make()
    theta = np.random.default_rng(0).normal(size=(mdp.S, mdp.A)) * 0.5
    _, grad = exact_policy_gradient(mdp, theta)
    fd = finite_differences(mdp, theta)
    mask = mdp.action_mask & ~mdp.terminal[:, None]
    np.testing.assert_allclose(grad[mask], fd[mask], rtol=1e-5, atol=1e-6)


def test_softmax_respects_the_action_mask():
    mdp = examples.gamblers(goal=8)
    pi = softmax_from_logits(np.zeros((mdp.S, mdp.A)), mdp.action_mask)
    assert np.all(pi[~mdp.action_mask] == 0)
    np.testing.assert_allclose(pi.sum(1), 1.0)


def z_scores(g, exact):
    mean, se = g.mean(0), g.std(0, ddof=1) / np.sqrt(len(g))
    keep = se > 0
    return np.abs(mean - exact)[keep] / se[keep]


def test_discounted_and_baseline_estimators_are_unbiased():
    mdp = examples.three_state()
    theta = np.random.default_rng(1).normal(size=(mdp.S, mdp.A))
    _, exact = exact_policy_gradient(mdp, theta)
    for weighting in ("discounted", "baseline"):
        g = sampled_gradients(mdp, theta, 20_000, 200, weighting, seed=2)
        assert z_scores(g, exact).max() < 5, weighting


def test_lesson_estimator_unbiased_only_without_discount():
    episodic = examples.small_gridworld()  # gamma = 1: G_t = gamma^t G_t
    theta = np.random.default_rng(3).normal(size=(episodic.S, episodic.A)) * 0.3
    _, exact = exact_policy_gradient(episodic, theta)
    g = sampled_gradients(episodic, theta, 20_000, 2000, "lesson", seed=4)
    assert z_scores(g, exact).max() < 5
    discounted = examples.three_state()  # gamma = 0.9: dropping gamma^t biases it
    theta = np.random.default_rng(5).normal(size=(discounted.S, discounted.A))
    _, exact = exact_policy_gradient(discounted, theta)
    g = sampled_gradients(discounted, theta, 20_000, 200, "lesson", seed=6)
    assert z_scores(g, exact).max() > 10


def test_baseline_lowers_the_variance():
    mdp = examples.three_state()
    theta = np.zeros((mdp.S, mdp.A))
    r = estimator_report(mdp, theta, episodes=4000, seed=7)
    assert r["baseline"]["total_variance"] < 0.5 * r["discounted"]["total_variance"]
    assert r["discounted"]["bias"] < 5 * r["discounted"]["bias_se"]
    assert r["lesson"]["bias"] > 10 * r["lesson"]["bias_se"]


def test_gradient_errors():
    mdp = examples.three_state()
    with pytest.raises(ValueError, match=r"theta must have shape \(S, A\) = \(3, 2\)"):
        exact_policy_gradient(mdp, np.zeros((2, 2)))
    with pytest.raises(ValueError, match="weighting must be one of"):
        sampled_gradients(mdp, np.zeros((3, 2)), 10, 10, "causal")
