"""RLHF in miniature (the lesson's exercise 4), runnable on a CPU in under a minute.

A synthetic language (``language``), a tiny GRU language model pi_ref pretrained on it
(``model``, ``pretrain``), a hidden gold score and Bradley-Terry labels (``preferences``),
a reward model r_phi fit to them (``reward_model``), and REINFORCE on the token MDP against
r_phi - beta KL(pi_theta || pi_ref) (``finetune``), tied together by ``run`` and swept over
beta by ``sweep``. Settings: ``settings.RLHFSettings``.
"""

from rlfoundations.rlhf.settings import RLHFSettings, SweepSettings

__all__ = ["RLHFSettings", "SweepSettings"]
