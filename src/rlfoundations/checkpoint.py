"""Checkpoints: what a run needs to continue as if it had never stopped, in one file.

    run_dir/checkpoint.safetensors
      tensors    the networks ("policy.*", "value.*"), the normalizers' statistics
                 ("obs_norm.*", "reward_norm.*"), Adam's moments and step counts
                 ("optim.<i>.<key>"), the minibatch shuffler's state, torch's global RNG,
                 the actor's pre-drawn noise block, the episode returns so far
      metadata   {"state": JSON}: counters, the optimizer's parameter groups, the numpy
                 Generator states of the actor, the training envs and the evaluation envs,
                 the trainer's bookkeeping (next evaluation, solved at, last evaluation),
                 and how many rows of progress.csv the checkpoint covers

The trainer writes it with :func:`save_run` at a batch boundary and reads it back with
:func:`load_run`. :func:`state_tensors` and :func:`load_state_tensors` are the one way a
set of networks and normalizers becomes "<name>.<key>" tensors and back: the checkpoint,
model.safetensors (``runs.save_modules``) and the trainer's last good model use them.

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
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
import torch

from rlfoundations.runs import atomic_write, clean_json, regular_file

if TYPE_CHECKING:
    from rlfoundations.algos.base import Algorithm
    from rlfoundations.rollout import Collector

CHECKPOINT_FILE = "checkpoint.safetensors"


class Stateful(Protocol):
    """A network (tensors) or a normalizer (numpy arrays): anything with a state dict."""

    def state_dict(self) -> Mapping[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any], /) -> Any: ...


def state_tensors(parts: Mapping[str, Stateful | None]) -> dict[str, torch.Tensor]:
    """Every part's state dict in one flat dict, keys "<part>.<key>" ("policy.net.0.weight",
    "obs_norm.mean"), as detached copies (numpy arrays become tensors); a part that is None
    (no normalizer, say) is left out. :func:`load_state_tensors` reads it back; it is what
    model.safetensors and the checkpoint's networks and normalizers hold."""
    out: dict[str, torch.Tensor] = {}
    for name, part in parts.items():
        if part is None:
            continue
        for key, value in part.state_dict().items():
            tensor = (value.detach().clone() if isinstance(value, torch.Tensor)
                      else torch.from_numpy(np.array(value)))
            out[f"{name}.{key}"] = tensor
    return out


def load_state_tensors(parts: Mapping[str, Stateful | None],
                       tensors: Mapping[str, torch.Tensor]) -> None:
    """Load what :func:`state_tensors` wrote into ``parts``: each one its "<part>." keys,
    the prefix taken off (a network gets tensors, strictly; a normalizer numpy arrays).

    A tensor of another dtype than the part's own is a ``TensorMismatch`` (a ValueError)
    naming it: torch would cast an int32 or float64 tensor silently. A part whose keys or
    shapes do not fit raises its own error (torch's RuntimeError, KeyError, ValueError).
    The caller names the file."""
    for name, part in parts.items():
        if part is None:
            continue
        prefix = f"{name}."
        state = {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}
        _check_dtypes(name, state, part.state_dict())
        if isinstance(part, torch.nn.Module):
            part.load_state_dict(state, strict=True)
        else:
            part.load_state_dict({k: v.numpy() for k, v in state.items()})


class TensorMismatch(ValueError):
    """A stored tensor of another dtype than the part it loads into."""


def _check_dtypes(name: str, state: Mapping[str, torch.Tensor], own: Mapping[str, Any]
                  ) -> None:
    """Refuse a tensor of ``state`` whose dtype is not that of the part's own entry of the
    same key (torch's ``load_state_dict`` and numpy would cast it silently; shapes and keys
    the loaders check themselves)."""
    for key, value in state.items():
        if key not in own:
            continue
        mine = own[key]
        dtype = (mine.dtype if isinstance(mine, torch.Tensor)
                 else torch.from_numpy(np.asarray(mine)).dtype)
        if value.dtype != dtype:
            raise TensorMismatch(
                f"tensor {name}.{key} is {str(value.dtype).removeprefix('torch.')}, the "
                f"{name}'s is {str(dtype).removeprefix('torch.')} (a model is loaded as "
                "it was saved, never cast)")


def save(path: str | Path, tensors: dict[str, torch.Tensor], state: dict[str, Any]) -> None:
    """Write ``tensors`` and the JSON ``state`` to one safetensors file, atomically."""
    from safetensors.torch import save as st_save

    flat = {k: v.detach().clone().contiguous() for k, v in tensors.items()}
    atomic_write(path, st_save(flat, metadata={"state": json.dumps(state)}))


def load(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """The tensors and the JSON state of a checkpoint written by :func:`save`."""
    from safetensors import safe_open

    path = regular_file(path, f"{path} not found: the run has no checkpoint to resume from")
    try:
        with safe_open(str(path), framework="pt") as f:
            tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 - not a dict
            meta = f.metadata() or {}
        state = json.loads(meta["state"])
    except Exception as exc:  # a damaged file: safetensors raises its own error types
        raise ValueError(f"{path}: not a readable checkpoint ({exc})") from None
    return tensors, state


@dataclass
class RunRecord:
    """The trainer's part of a checkpoint: its bookkeeping (JSON-able, the episode returns
    apart), how many rows of progress.csv it covers, and torch's global RNG state."""

    run: dict[str, Any]
    returns: list[float]
    progress_rows: int
    torch_rng: torch.Tensor
    settings: dict[str, Any] | None = None
    """The settings the run was written with (None in checkpoints from before they were
    kept): a resume refuses a config.json that changes one of them."""


def save_run(path: str | Path, record: RunRecord, agent: Algorithm, collector: Collector,
             eval_collector: Collector) -> None:
    """Write the checkpoint of a run at a batch boundary: the algorithm's state, the
    trainer's ``record``, and the RNG states of the training and evaluation envs."""
    from rlfoundations.envs import rng_states

    tensors, agent_state = agent.state_for_checkpoint()
    tensors["rng.torch"] = record.torch_rng
    tensors["returns"] = torch.tensor(record.returns, dtype=torch.float64)
    state = {"agent": agent_state, "run": record.run, "progress_rows": record.progress_rows,
             "envs": rng_states(collector.envs), "collector_seed": collector.seed,
             "eval_envs": rng_states(eval_collector.envs),
             "eval_seed": eval_collector.seed, "settings": record.settings}
    save(path, tensors, clean_json(state))


def load_run(path: str | Path, agent: Algorithm, collector: Collector,
             eval_collector: Collector) -> RunRecord:
    """Restore a checkpoint written by :func:`save_run` into ``agent`` and the collectors'
    envs; the trainer's record. A checkpoint that does not fit them (other networks, another
    number of envs) is a ValueError that names the file."""
    from rlfoundations.envs import rng_states, set_rng_states

    path = Path(path)
    tensors, state = load(path)
    check_finite(path, tensors)
    try:
        try:
            if len(state["envs"]) != len(rng_states(collector.envs)):
                raise ValueError(f"it was written for {len(state['envs'])} envs")
            agent.load_checkpoint(tensors, state["agent"])
        except TensorMismatch as exc:
            raise ValueError(f"{path}: {exc}") from None
        except (RuntimeError, KeyError, ValueError) as exc:
            raise ValueError(f"{path} does not match the settings in config.json "
                             f"({str(exc).splitlines()[0]})") from None
        set_rng_states(collector.envs, state["envs"])
        collector.seed = state["collector_seed"]
        set_rng_states(eval_collector.envs, state["eval_envs"])
        eval_collector.seed = state["eval_seed"]
        record = RunRecord(run=state["run"], returns=tensors["returns"].tolist(),
                           progress_rows=state["progress_rows"],
                           torch_rng=tensors["rng.torch"], settings=state.get("settings"))
    except (TypeError, AttributeError) as exc:
        raise ValueError(f"{path}: its state is not what a checkpoint holds ({exc})") from None
    return record


def check_finite(path: str | Path, tensors: Mapping[str, torch.Tensor]) -> None:
    """Refuse a checkpoint whose floating-point tensors hold NaN or inf (a diverged or
    damaged run): one line naming the file and the first such tensor."""
    for key, value in tensors.items():
        if value.is_floating_point() and not bool(torch.isfinite(value).all()):
            raise ValueError(f"{path}: {key} holds non-finite values (NaN or inf): a diverged "
                             "or damaged checkpoint is not resumed (nothing in the run "
                             "directory was changed)")


def check_counters(path: str | Path, run: Mapping[str, Any], progress_rows: Any,
                   rows: list[dict], agent_counts: tuple[int, int],
                   returns: list[float]) -> None:
    """Refuse a checkpoint whose counters disagree with each other or with progress.csv:
    the trainer's env steps against the algorithm's, the episodes against the returns and
    the episode rows, the updates against the update rows, and the rows it covers against
    the rows the file holds."""
    if not isinstance(run, Mapping):
        raise ValueError(f"{path}: the trainer's state is a JSON {type(run).__name__}, not an "
                         "object")
    env_steps, episodes = agent_counts
    updates = run.get("updates")

    def bad(what: str) -> ValueError:
        return ValueError(f"{path}: {what}; the checkpoint and progress.csv do not agree, so "
                          "the run cannot be resumed from it")

    for name, value in (("env_steps", run.get("env_steps")), ("updates", updates),
                        ("progress_rows", progress_rows)):
        if not isinstance(value, int) or isinstance(value, bool) or value < 0:
            raise bad(f"{name} is {value!r}, not a count")
    if run["env_steps"] != env_steps:
        raise bad(f"the trainer counted {run['env_steps']} env steps, the algorithm "
                  f"{env_steps}")
    if progress_rows > len(rows):
        raise bad(f"it covers {progress_rows} rows of progress.csv, which holds {len(rows)}")
    covered = rows[:progress_rows]
    kinds = [r.get("kind") for r in covered]
    if not len(returns) == episodes == kinds.count("episode"):
        raise bad(f"{len(returns)} episode returns, {episodes} episodes counted and "
                  f"{kinds.count('episode')} episode rows")
    if updates != kinds.count("update"):
        raise bad(f"{updates} updates counted and {kinds.count('update')} update rows")
    # a checkpoint is written after a batch is logged: its env steps are the last update's
    last = [r.get("env_steps") for r in covered if r.get("kind") == "update"][-1:] or [0]
    if env_steps != last[0]:
        raise bad(f"it counts {env_steps} env steps, where its last update row is at "
                  f"{last[0]}")
