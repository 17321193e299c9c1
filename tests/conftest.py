"""Shared fixtures: a tiny deterministic env whose every number can be worked by hand."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest


class CountingEnv(gym.Env):
    """obs = [t, env_offset]; reward r_t = t + 1; terminates after ``length`` steps.

    With ``terminate=False`` it never terminates and only a TimeLimit ends it (truncation).
    """

    metadata = {"render_modes": []}

    def __init__(self, length: int = 3, offset: float = 0.0, terminate: bool = True):
        self.length, self.offset, self.terminate = length, offset, terminate
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
        self.action_space = gym.spaces.Discrete(2)
        self.t = 0

    def _obs(self):
        return np.array([self.t, self.offset], dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        reward = float(self.t)
        terminated = self.terminate and self.t >= self.length
        return self._obs(), reward, terminated, False, {}


@pytest.fixture
def counting_env():
    return CountingEnv


@pytest.fixture(autouse=True)
def _headless(monkeypatch):
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    monkeypatch.setenv("SDL_AUDIODRIVER", "dummy")


def sigint_default() -> None:
    """A ``preexec_fn``: in the child, before exec, SIGINT as a terminal delivers it, whatever
    this process inherited (a suite started in the background, ``make test &``, has SIGINT
    ignored, and a child started so keeps ignoring it: it would never see a test's Ctrl-C)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.fixture(autouse=True)
def _sigint_disposition_kept():
    """A test that leaves SIGINT changed (ignored, say) changes every later test in its
    process, and every child it starts: a child started with SIGINT ignored never sees a
    Ctrl-C. Fail the test that did it, and put the disposition back."""
    import signal

    before = signal.getsignal(signal.SIGINT)
    yield
    after = signal.getsignal(signal.SIGINT)
    if after is not before:
        signal.signal(signal.SIGINT, before)
        pytest.fail(f"the test left SIGINT's handler {after!r} (it was {before!r})")


def pytest_configure(config):
    """One torch thread in each test process: pytest-xdist runs a process per core, and
    torch's default of a thread per core in each would oversubscribe them (the trainer sets
    its own count while it runs; tests that call an update directly get this one)."""
    import torch

    torch.set_num_threads(1)


# The tests that take longest (several seconds of CPU each: the notebooks, and those that
# start processes: sweeps, Ctrl-C and SIGKILL, a CLI run), by node id prefix.
LONGEST = (
    "tests/test_notebooks.py::test_notebook_runs",
    "tests/test_reliability.py",
    "tests/test_long_runs.py",
    "tests/test_experiments.py",
    "tests/test_rlhf.py",
    "tests/test_cli_train.py",
    "tests/test_mujoco_path.py",
    "tests/test_td.py",
)


def pytest_collection_modifyitems(config, items):
    """The longest tests first (in the order of LONGEST), the rest in their usual order.
    pytest-xdist (make test's -n 2) hands tests out in this order: a long one left for the
    end would keep one worker busy while the other has nothing left to do."""
    def rank(item) -> int:
        return next((i for i, prefix in enumerate(LONGEST) if item.nodeid.startswith(prefix)),
                    len(LONGEST))

    items.sort(key=rank)
