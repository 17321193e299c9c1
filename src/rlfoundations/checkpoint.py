"""Checkpoints: what a run needs to continue as if it had never stopped, in one file.

    run_dir/checkpoint.safetensors
      tensors    the networks ("policy.*", "value.*"), Adam's moments and step counts
                 ("optim.<i>.<key>"), the minibatch shuffler's state, torch's global RNG,
                 the actor's pre-drawn noise block, the episode returns so far
      metadata   {"state": JSON}: counters, the optimizer's parameter groups, the numpy
                 Generator states of the actor, the training envs and the evaluation envs,
                 the trainer's bookkeeping (next evaluation, solved at, last evaluation),
                 and how many rows of progress.csv the checkpoint covers

One file written atomically (``runs.atomic_write``): a run killed at any moment leaves the
previous checkpoint or the new one, never a mix. safetensors stores the tensors and its
string metadata carries the JSON, so loading never unpickles anything.

Exactness. Whole-episode collection (REINFORCE) starts every batch from a reset, so at a
batch boundary the envs hold nothing but their RNG: a resumed run is the uninterrupted run,
step for step. Fixed-length rollouts (A2C, PPO) are cut mid-episode at a batch boundary;
a resumed run starts its envs from a reset (their RNG restored), so the episodes in flight
at the checkpoint are lost and the run continues statistically, not bit for bit, the same.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from rlfoundations.runs import atomic_write

CHECKPOINT_FILE = "checkpoint.safetensors"


def save(path: str | Path, tensors: dict[str, torch.Tensor], state: dict[str, Any]) -> None:
    """Write ``tensors`` and the JSON ``state`` to one safetensors file, atomically."""
    from safetensors.torch import save as st_save

    flat = {k: v.detach().clone().contiguous() for k, v in tensors.items()}
    atomic_write(path, st_save(flat, metadata={"state": json.dumps(state)}))


def load(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """The tensors and the JSON state of a checkpoint written by :func:`save`."""
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: the run has no checkpoint to resume from")
    try:
        with safe_open(str(path), framework="pt") as f:
            tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 - not a dict
            meta = f.metadata() or {}
        state = json.loads(meta["state"])
    except Exception as exc:  # a damaged file: safetensors raises its own error types
        raise ValueError(f"{path}: not a readable checkpoint ({exc})") from None
    return tensors, state
