"""One switch for every fast path: run the plain reference beside which each one stands.

Every fast path in the library (the hand-written PPO update, the lean MuJoCo steps, the
Pendulum vector env, the sparse Bellman kernel, ...) has a plain reference that computes
the same thing, and a test comparing the two. This module is the one place that says which
of them runs:

    RLF_REFERENCE=1 rlf train ...           the environment variable, for a whole process
    with reference_paths(): train(...)      the Python API, for a block of code

A fast path asks :func:`forced` before it takes its shortcut. A fast path that cannot run
on this build (a private torch kernel missing, say) calls :func:`fell_back`, which warns
once and is recorded; :func:`summary` is what a run writes to ``summary.json``.

Workers inherit the switch through the environment variable: a sweep started inside
``reference_paths()`` sets it for its subprocesses too.

The fast paths, where each asks (and when), its reference, the test that compares the two
(in tests/), and whether they agree bit for bit ("bit") or to rounding ("close", the
tolerance in the test). tests/test_reference_switch.py checks that each one gives way
under the switch and that short learning runs agree both ways; benchmarks/fast_paths.py
times what each wins end to end: one that wins under 10% on the runs it exists for goes.

====================== ====================== ======================== ==================== =====
fast path              asks (when)            its reference            its test             same
====================== ====================== ======================== ==================== =====
PPO update by hand     ``algos/ppo.py``       the autograd loop of     test_ppo_fast.py     close
                       (per update)           ``PPO.learn``
lean Hopper-v5 and     ``envs.make_env``      Gymnasium's own env      test_lean_envs.py    bit
Walker2d-v5 step       (construction)         class
Pendulum vector env    ``envs.make_env``      ``SerialVectorEnv`` of   test_pendulum_vec.py close
                       (construction)         ``gym.make`` envs
sweep kernel (threads, ``SweepOperator.       ``matvec_reference``:    test_mdp_model.py,   close
column blocks, scipy   matvec`` (per call)    init + P @ x, one        test_mdp_core.py
private kernels)                              scipy product
one-episode collector  ``Collector.episodes`` ``_batched_episodes``    test_on_policy_path  bit
                       (per call)
one-env step collector ``Collector.steps``    ``_batched_steps``       test_on_policy_path  bit
                       (per call)
numpy actor            ``nn.make_actor``      ``TorchActor``           test_on_policy_path, close
                       (construction)                                  test_nn.py
DQN, SAC and TD3 step  ``algos/dqn.py``,      the autograd step        test_offpolicy.py    close
by hand                ``sac.py``, ``td3.py`` (``reference_step``)
                       (per step)
====================== ====================== ======================== ==================== =====

Not switched, on purpose: Gymnasium's own ``CartPoleVectorEnv`` (Gymnasium's, not ours,
and no twin of the serial loop: it draws every reset from one RNG); the thread count of
``threads.py`` (the same floats by construction, a test checks it); the PPO update's private
fused Adam, whose absence is :func:`fell_back`'s case, not the switch's.
"""

from __future__ import annotations

import contextlib
import os
import warnings
from collections.abc import Iterator

ENV_VAR = "RLF_REFERENCE"
_FALLBACKS: dict[str, str] = {}


def forced() -> bool:
    """Whether every fast path must take its reference (``RLF_REFERENCE`` set, not "0")."""
    return os.environ.get(ENV_VAR, "0").strip().lower() not in ("", "0", "false", "no")


@contextlib.contextmanager
def reference_paths(on: bool = True) -> Iterator[None]:
    """Force the reference paths (``on``) or the fast ones (``on=False``) inside the block;
    the environment variable is set for the block, so subprocesses follow it too."""
    old = os.environ.get(ENV_VAR)
    os.environ[ENV_VAR] = "1" if on else "0"
    try:
        yield
    finally:
        if old is None:
            os.environ.pop(ENV_VAR, None)
        else:
            os.environ[ENV_VAR] = old


def fell_back(name: str, why: str) -> None:
    """Record that the fast path ``name`` is not available here (``why``): one warning per
    path and process, and the reason in :func:`summary`."""
    if name not in _FALLBACKS:
        _FALLBACKS[name] = why
        warnings.warn(f"rlfoundations: {name} falls back to its reference ({why})",
                      RuntimeWarning, stacklevel=2)


def summary() -> dict[str, object]:
    """What a run records of its paths: the switch, and the fast paths that fell back."""
    return {"reference": forced(), "fallbacks": dict(sorted(_FALLBACKS.items()))}
