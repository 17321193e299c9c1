"""The algorithms: on-policy (``base.OnPolicyAlgorithm``: REINFORCE, A2C, PPO, a loss each)
and off-policy (``offpolicy.OffPolicyAlgorithm``: DQN, SAC, TD3, a gradient step each)."""

from typing import Any

from rlfoundations.algos.a2c import A2C
from rlfoundations.algos.base import Algorithm, OnPolicyAlgorithm
from rlfoundations.algos.dqn import DQN
from rlfoundations.algos.offpolicy import OffPolicyAlgorithm
from rlfoundations.algos.ppo import PPO
from rlfoundations.algos.reinforce import Reinforce
from rlfoundations.algos.sac import SAC
from rlfoundations.algos.td3 import TD3

ALGORITHMS: dict[str, Any] = {a.name: a for a in (Reinforce, A2C, PPO, DQN, SAC, TD3)}
"""Algorithm classes by name; each builds an object of the ``Algorithm`` protocol."""

__all__ = ["A2C", "ALGORITHMS", "DQN", "PPO", "SAC", "TD3", "Algorithm", "OffPolicyAlgorithm",
           "OnPolicyAlgorithm", "Reinforce"]
