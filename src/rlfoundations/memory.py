"""Memory: what a setting needs, estimated before anything is allocated, against what this
machine has.

A size a user can type (``--hidden 1000000000``, ``n_steps x num_envs``, a replay buffer of
10^9 transitions) would otherwise be allocated until the kernel kills the process with no
word. The rule here: estimate the bytes from the settings alone, and refuse (one line, the
estimate and what is available in it) what cannot fit.

    check_fits(what, nbytes)     ValueError when nbytes is more than available_bytes(); the
                                 one check every allocation of a user-chosen size calls
    available_bytes()            what this process can still take (None: unknown)
    training_bytes(...)          a training run's networks, rollout and evaluation buffers
    check_training(...)          check_fits on training_bytes, the parts named
    keep_freed_memory()          glibc's malloc keeps freed blocks (no page faults a step);
                                 the trainer calls it when a run starts

Torch-free and numpy-free (the tabular CLI uses it too). The estimates are lower bounds of
the real use (Python objects, the envs themselves and allocator slack are not counted), so
what they refuse cannot fit; what they let through may still be tight.
"""

from __future__ import annotations

import numbers
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

FLOAT32 = 4
# Copies of each float32 parameter that training holds: the weights, their gradients,
# Adam's two moments (m_t, v_t), the trainer's last good copy of the weights, and a
# checkpoint's serialized weights and moments (three more while it is written).
PARAMETER_COPIES = 8
# PPO's hand-written update (algos.ppo_fast) keeps its own flat weights, gradients and moments.
PPO_FAST_COPIES = 4
# Episode length assumed where an env's spec gives none (REINFORCE and evaluation collect
# whole episodes; the collector itself cuts an episode at 100,000 steps).
UNKNOWN_EPISODE_STEPS = 1000


def size_text(nbytes: float) -> str:
    """``nbytes`` for a message: "112 GiB", "3.2 MiB", "640 KiB"."""
    for unit, scale in (("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if nbytes >= scale or unit == "KiB":
            value = max(nbytes, 0) / scale
            return f"{value:,.0f} {unit}" if value >= 100 else f"{value:.3g} {unit}"
    raise AssertionError  # pragma: no cover


def available_bytes() -> int | None:
    """The memory this process can still take, in bytes, or None where it cannot be told
    (then nothing is refused).

    Linux: /proc/meminfo's MemAvailable (free memory plus the page cache the kernel can
    drop), lowered to what a cgroup's limit leaves (a container's memory.max minus its
    memory.current). Elsewhere: the free physical pages, ``os.sysconf("SC_AVPHYS_PAGES")``
    times the page size.
    """
    found = _meminfo_available()
    if found is None:
        try:
            found = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (AttributeError, OSError, ValueError):
            found = None
    left = _cgroup_left()
    if left is not None:
        found = left if found is None else min(found, left)
    return found if found is None or found > 0 else None


def _meminfo_available() -> int | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024  # kB
    except (OSError, ValueError, IndexError):
        pass
    return None


def _cgroup_left() -> int | None:
    """A cgroup's memory limit minus its use (v2: memory.max, memory.current; v1:
    memory.limit_in_bytes, memory.usage_in_bytes), or None without a limit."""
    root = Path("/sys/fs/cgroup")
    own: list[Path] = []
    try:
        for line in Path("/proc/self/cgroup").read_text().splitlines():
            if line.startswith("0::"):
                own.append(root / line[3:].strip().lstrip("/"))
    except OSError:
        pass
    candidates = [(d / "memory.max", d / "memory.current") for d in [*own, root]]
    candidates.append((root / "memory" / "memory.limit_in_bytes",
                       root / "memory" / "memory.usage_in_bytes"))
    for limit_file, used_file in candidates:
        try:
            limit_text = limit_file.read_text().strip()
            used = int(used_file.read_text().strip())
        except (OSError, ValueError):
            continue
        if limit_text == "max" or not limit_text.isdigit() or int(limit_text) >= 2**60:
            return None  # no limit (v1 writes a huge number for none)
        return max(int(limit_text) - used, 0)
    return None


def check_fits(what: str, nbytes: int, hint: str = "") -> None:
    """Refuse an allocation of ``nbytes`` that this machine cannot hold: a ValueError, one
    line, "WHAT needs about X GiB, this machine has Y GiB available[; HINT]". Call it with
    the estimate before allocating (a replay buffer, a rollout, a trace); nothing is
    refused where the available memory cannot be told."""
    available = available_bytes()
    if available is None or nbytes <= available:
        return
    raise ValueError(f"{what} needs about {size_text(nbytes)}, this machine has "
                     f"{size_text(available)} available" + (f"; {hint}" if hint else ""))


def mlp_parameters(sizes: Sequence[int]) -> int:
    """Weights and biases of an MLP with layer sizes ``sizes`` (inputs, hidden..., outputs):
    sum over layers of n_in * n_out + n_out."""
    return sum(a * b + b for a, b in zip(sizes[:-1], sizes[1:], strict=False))


def _dims(space: Any) -> tuple[int, bool] | None:
    """(size, discrete) of a Gymnasium space, by duck typing: a Discrete's n, a Box's
    number of entries; None for what the policies do not take (they say so themselves)."""
    n = getattr(space, "n", None)
    if isinstance(n, numbers.Integral):  # numpy's integers too
        return int(n), True
    shape = getattr(space, "shape", None)
    if not isinstance(shape, tuple) or not shape:
        return None
    size = 1
    for d in shape:
        size *= int(d)
    return size, False


def training_bytes(settings: Any, obs_dim: int, action_dim: int, discrete: bool,
                   max_episode_steps: int | None) -> dict[str, int]:
    """The bytes a training run allocates that its settings size, by part.

    networks    (policy + value parameters) x 4 bytes x PARAMETER_COPIES (+ PPO_FAST_COPIES
                with PPO's fast update); the policy is obs_dim -> hidden -> action_dim
                logits (Categorical) or means, plus a log std per action (Gaussian); the
                value network obs_dim -> vf_hidden -> 1, or one head on the policy's trunk
                (shared_trunk), and none for REINFORCE without a value baseline
    rollout     one batch of transitions: n_steps x num_envs (A2C, PPO), or
                episodes_per_update x max_episode_steps (REINFORCE: whole episodes); per
                transition the observation and the action twice (numpy, then torch), the
                reward, the flags, values, log-probabilities, advantages and returns
    activations each hidden layer's output and its gradient, for every row that a gradient
                step takes (PPO: a minibatch of batch_size; A2C, REINFORCE: the batch)
    evaluation  eval_episodes whole episodes at once: eval_episodes x max_episode_steps
                observations

    Settings without a rollout (an algorithm that brings its own buffer) count networks and
    evaluation only; such an algorithm checks its buffer itself (:func:`check_fits`).
    """
    get = getattr
    hidden = get(settings, "hidden", None)
    hidden = tuple(hidden) if hidden is not None else ((64, 64) if discrete else (64,))
    vf_hidden = tuple(get(settings, "vf_hidden", (64, 64)))
    policy = mlp_parameters([obs_dim, *hidden, action_dim]) + (0 if discrete else action_dim)
    value = 0
    if get(settings, "baseline", "value") == "value":
        value = (hidden[-1] + 1 if get(settings, "shared_trunk", False)
                 else mlp_parameters([obs_dim, *vf_hidden, 1]))
    copies = PARAMETER_COPIES + (PPO_FAST_COPIES if get(settings, "fast_update", False)
                                 else 0)
    episode = max_episode_steps or UNKNOWN_EPISODE_STEPS
    num_envs = int(get(settings, "num_envs", 1))
    if get(settings, "n_steps", None) is not None:
        rows = int(settings.n_steps) * num_envs
    elif get(settings, "episodes_per_update", None) is not None:
        rows = int(settings.episodes_per_update) * episode
    else:
        rows = 0
    action_bytes = 8 if discrete else FLOAT32 * action_dim
    per_transition = 2 * (FLOAT32 * obs_dim + action_bytes) + 8 + 3 + 4 * 8
    widths = sum(hidden) + (0 if value == 0 else sum(vf_hidden))
    eval_rows = int(get(settings, "eval_episodes", 0)) * episode
    return {
        "networks": (policy + value) * FLOAT32 * copies,
        "rollout": (rows + num_envs) * per_transition,
        "activations": int(get(settings, "batch_size", rows)) * widths * FLOAT32 * 2,
        "evaluation": eval_rows * (FLOAT32 * obs_dim + action_bytes + 11),
    }


def check_training(settings: Any, observation_space: Any, action_space: Any,
                   max_episode_steps: int | None) -> None:
    """Refuse, before anything is built, a training run whose networks and buffers
    (:func:`training_bytes`) this machine cannot hold: one line with the estimate, its
    parts, and the settings that size them."""
    obs, act = _dims(observation_space), _dims(action_space)
    if obs is None or act is None or obs[1]:
        return  # a space the policies refuse, with their own message
    parts = training_bytes(settings, obs[0], act[0], act[1], max_episode_steps)
    total = sum(parts.values())
    shown = ", ".join(f"{name} {size_text(n)}" for name, n in parts.items() if n >= 2**20)
    check_fits(f"settings: this run ({shown or 'networks and buffers'})", total,
               "make hidden, vf_hidden, n_steps, num_envs, episodes_per_update or "
               "eval_episodes smaller")


# glibc's mallopt parameters (malloc.h) and the values a training process sets
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
KEEP_BELOW = 32 * 2**20  # the largest threshold mallopt accepts on 64-bit Linux
TRIM_ABOVE = 64 * 2**20


def keep_freed_memory() -> bool:
    """Make this process's allocator keep the memory it frees for the next allocation, not
    give it back to the kernel; whether it could (glibc's ``mallopt``; elsewhere False and
    nothing changes).

    Why: a gradient step allocates its activations (a 256-row batch through two 256-wide
    critics: 512 KiB a tensor) and frees them, thousands of times a minute. glibc's default
    threshold for handing such blocks to ``mmap`` moves with what was freed before, and the
    top of a heap above its trim threshold goes back to the kernel: with torch at two
    threads it falls into a state where each step maps fresh pages, hundreds of page faults
    a step, and the same step takes about a tenth longer (``benchmarks/offpolicy_update.py``
    counts them). Fixed thresholds (blocks under ``KEEP_BELOW`` from the heap, heaps
    trimmed only above ``TRIM_ABOVE``) keep the pages mapped; the cost is a process that
    holds up to ``TRIM_ABOVE`` more than it uses. The trainer sets it when a run starts."""
    import ctypes

    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):  # not glibc (macOS, Windows): nothing to set
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(M_MMAP_THRESHOLD, KEEP_BELOW)) and bool(
        mallopt(M_TRIM_THRESHOLD, TRIM_ABOVE))
