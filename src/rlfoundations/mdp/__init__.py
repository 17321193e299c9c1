"""Tabular MDPs (lesson sections 71.1-71.4): model, Bellman backups, solvers, policies.

    TabularMDP            the tuple (S, A, P, R, gamma), P stored as CSR (S*A, S)
    policy_evaluation     V^pi, Q^pi: exact linear solve or iterative sweeps
    value_iteration       V*, Q*, greedy policy, with a guaranteed ||V - V*|| <= tol
    policy_iteration      exact evaluation + greedy improvement
    modified_policy_iteration
    q_from_v, advantage, bellman_backup, bellman_residual
    greedy_policy, softmax_policy, epsilon_greedy_policy, uniform_policy
    examples              three_state, gridworld, small_gridworld, gamblers, from_gymnasium
    load_json, save_json  the JSON file format (docs/mdp.md)
    exact_policy_gradient the policy gradient of a tabular softmax policy, exactly
    sampled_gradients     REINFORCE estimates of it, one per simulated episode
"""

from . import examples
from .bellman import advantage, bellman_backup, bellman_residual, q_from_v
from .gradient import exact_policy_gradient, sampled_gradients, softmax_from_logits
from .io import from_dict, load_json, save_json, to_dict
from .model import TabularMDP
from .policies import epsilon_greedy_policy, greedy_policy, softmax_policy, uniform_policy
from .solvers import (
    SolveResult,
    modified_policy_iteration,
    policy_evaluation,
    policy_iteration,
    value_iteration,
)

__all__ = [
    "SolveResult",
    "TabularMDP",
    "advantage",
    "bellman_backup",
    "bellman_residual",
    "epsilon_greedy_policy",
    "examples",
    "exact_policy_gradient",
    "from_dict",
    "greedy_policy",
    "load_json",
    "modified_policy_iteration",
    "policy_evaluation",
    "policy_iteration",
    "q_from_v",
    "sampled_gradients",
    "save_json",
    "softmax_from_logits",
    "softmax_policy",
    "to_dict",
    "uniform_policy",
    "value_iteration",
]
