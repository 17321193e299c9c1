"""Tabular TD learning: V and Q learned from samples, measured against the exact answers.

    sampling     N copies of a TabularMDP stepped together (s' ~ P(.|s,a), r = R(s,a))
    schedules    epsilon, temperature and step sizes over episodes
    prediction   V^pi from samples: Monte Carlo, TD(0), n-step TD, TD(lambda)
    control      Q from samples: SARSA, Q-learning, Expected SARSA, Double Q-learning,
                 n-step SARSA, soft Q-learning
    exact        Q*, soft value iteration, the exact value of many greedy policies at once
"""

from rlfoundations.td.control import CONTROL_ALGOS, ControlResult, ControlSettings, learn_q
from rlfoundations.td.exact import greedy_values, optimal_q, soft_value_iteration
from rlfoundations.td.schedules import Schedule

__all__ = ["CONTROL_ALGOS", "ControlResult", "ControlSettings", "Schedule", "greedy_values",
           "learn_q", "optimal_q", "soft_value_iteration"]
