"""The trainer's promises beside learning: a run leaves the process as it found it, writes
nothing until it starts, and the registries, the state-dict helper and the summary agree
with what they describe."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from rlfoundations import train
from rlfoundations.algos import ALGORITHMS
from rlfoundations.checkpoint import load_state_tensors, state_tensors
from rlfoundations.normalization import ObservationNormalizer
from rlfoundations.reference import reference_paths
from rlfoundations.settings import ALGORITHM_SETTINGS
from rlfoundations.trainer import Trainer, settings_for

TINY = dict(env="CartPole-v1", episodes=2, eval_episodes=2, save=False, quiet=True)


@pytest.fixture
def torch_globals():
    """torch at 3 threads and a known global RNG state; both put back after the test."""
    threads, rng = torch.get_num_threads(), torch.get_rng_state()
    torch.set_num_threads(3)
    torch.manual_seed(1234)
    yield torch.get_rng_state()
    torch.set_num_threads(threads)
    torch.set_rng_state(rng)


def _as_before(rng: torch.Tensor) -> None:
    assert torch.get_num_threads() == 3
    assert torch.equal(torch.get_rng_state(), rng)


def test_train_twice_leaves_torch_threads_and_rng_as_they_were(torch_globals):
    first = train("reinforce", seed=5, **TINY)
    _as_before(torch_globals)
    torch.rand(7)  # the caller's own draws do not reach the run
    second = train("reinforce", seed=5, **TINY)
    assert torch.get_num_threads() == 3
    for s in (first, second):
        for key in ("train_wall_s", "train_cpu_s"):
            s.pop(key)
    assert first == second


def test_building_a_trainer_leaves_torch_as_it_was(torch_globals):
    Trainer(settings_for("ppo", env="CartPole-v1", save=False, quiet=True))
    _as_before(torch_globals)


class Crash(RuntimeError):
    pass


@pytest.mark.parametrize("error", [Crash, KeyboardInterrupt])
def test_a_run_that_raises_or_is_interrupted_leaves_torch_as_it_was(torch_globals, error):
    trainer = Trainer(settings_for("reinforce", **TINY))

    def update(batch):
        assert torch.get_num_threads() == 1  # inside the run: the run's count
        raise error

    trainer.agent.update = update
    if error is Crash:
        with pytest.raises(Crash):
            trainer.run()
    else:
        assert trainer.run()["interrupted"] is True
    _as_before(torch_globals)


def test_a_trainer_writes_nothing_until_it_runs(tmp_path):
    run = tmp_path / "r"
    trainer = Trainer(settings_for("reinforce", env="CartPole-v1", episodes=2,
                                   eval_episodes=2, quiet=True, run_dir=str(run)))
    assert not run.exists()
    trainer.run()
    assert {"config.json", "summary.json", "model.safetensors"} <= {p.name for p in
                                                                    run.iterdir()}
    # overwrite: the old run's files stay until the new run starts
    stamp = (run / "config.json").stat().st_mtime_ns
    again = Trainer(settings_for("reinforce", env="CartPole-v1", episodes=1, eval_episodes=2,
                                 quiet=True, run_dir=str(run), overwrite=True))
    assert (run / "summary.json").exists() and (run / "config.json").stat().st_mtime_ns == stamp
    assert again.run()["episodes"] == 1
    with pytest.raises(RuntimeError, match="runs once"):
        again.run()


def test_the_two_registries_agree():
    assert list(ALGORITHMS) == list(ALGORITHM_SETTINGS)
    for name, cls in ALGORITHMS.items():
        assert cls.name == name
        assert cls.settings_type is ALGORITHM_SETTINGS[name]
        assert ALGORITHM_SETTINGS[name].algo == name


def test_state_tensors_round_trip_networks_and_normalizers():
    torch.manual_seed(0)
    net, norm = nn.Linear(3, 2), ObservationNormalizer(3, 10.0)
    norm(torch.randn(5, 3).numpy())
    saved = state_tensors({"policy": net, "obs_norm": norm, "value": None})
    assert set(saved) == {"policy.weight", "policy.bias", "obs_norm.mean", "obs_norm.var",
                          "obs_norm.count"}
    want_weight, want_mean, want_count = (net.weight.detach().clone(), norm.rms.mean.copy(),
                                        norm.rms.count)
    with torch.no_grad():
        net.weight.add_(1.0)  # a copy: the saved tensors do not move with the network
    norm(torch.randn(5, 3).numpy() + 4.0)
    assert torch.equal(saved["policy.weight"], want_weight)
    other, other_norm = nn.Linear(3, 2), ObservationNormalizer(3, 10.0)
    load_state_tensors({"policy": other, "obs_norm": other_norm}, saved)
    assert torch.equal(other.weight, want_weight)
    assert (other_norm.rms.mean == want_mean).all() and other_norm.rms.count == want_count
    with pytest.raises(RuntimeError, match="size mismatch"):
        load_state_tensors({"policy": nn.Linear(4, 2)}, saved)


def test_the_summary_says_which_paths_ran():
    assert train("reinforce", **TINY)["paths"] == {"reference": False, "fallbacks": {}}
    with reference_paths():
        assert train("reinforce", **TINY)["paths"]["reference"] is True
