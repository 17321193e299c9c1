"""Policy-gradient algorithms on the shared trainer: ``reinforce``, ``a2c``, ``ppo``.

Each module holds a settings dataclass (its fields are ``rlf train ALGO``'s options) and the
update that turns a batch of transitions into a gradient step.
"""
