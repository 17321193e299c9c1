"""rlfoundations: the foundations of reinforcement learning, exact and sampled.

Two halves that meet in the middle:

* ``rlfoundations.mdp``: tabular MDPs (S, A, P, R, gamma), Bellman equations, policy
  evaluation, value iteration and policy iteration, solved exactly.
* ``rlfoundations.train``: policy-gradient methods on Gymnasium environments, with run
  directories, evaluation and plots. One on-policy path (``rlfoundations.algos.base``):
  REINFORCE, A2C and PPO differ only in their loss and update schedule; their settings
  (``rlfoundations.settings``) import no torch.
"""

from rlfoundations._version import __version__


def train(algo="reinforce", **settings):
    """Train ``algo`` ("reinforce", "a2c" or "ppo", or a settings object such as
    ``PPOSettings(...)``) and return its summary dict.

    Mirrors ``rlf train ALGO``: keyword arguments are the command's settings, e.g.
    ``train("reinforce", env="CartPole-v1", seed=0, episodes=200)``.
    """
    from rlfoundations.trainer import train as _train

    return _train(algo, **settings)


__all__ = ["__version__", "train"]
