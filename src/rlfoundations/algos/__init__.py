"""On-policy algorithms, one path (``base.OnPolicyAlgorithm``) and a loss each."""

from rlfoundations.algos.a2c import A2C
from rlfoundations.algos.base import Algorithm, OnPolicyAlgorithm
from rlfoundations.algos.ppo import PPO
from rlfoundations.algos.reinforce import Reinforce

ALGORITHMS: dict[str, type[OnPolicyAlgorithm]] = {a.name: a for a in (Reinforce, A2C, PPO)}

__all__ = ["A2C", "ALGORITHMS", "PPO", "Algorithm", "OnPolicyAlgorithm", "Reinforce"]
