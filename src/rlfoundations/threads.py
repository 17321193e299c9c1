"""How many torch threads an update gets: fixed, or chosen by timing the updates themselves.

Why by timing: two threads run a 256-256 network's minibatch matmuls 1.7x faster on two
idle cores (a HalfCheetah-v5 PPO update: 153 -> 116 ms), but with another busy process on
the second core the same update took 343 ms against one thread's 139: OpenMP's threads
spin while they wait for each other. Which count is faster depends on what else the machine
runs, and that changes during a run, so the trainer measures: it alternates 1 and 2 threads
over the first updates, keeps the faster by the median time, and every ``probe_every``
updates times the other again for ``probes`` updates.

The count changes the speed only: with this torch build one and two threads give the same
numbers bit for bit (the matmuls are split between the threads by rows and batch entries,
each sum still made by one thread in one order). ``tests/test_threads.py`` checks it on a
HalfCheetah-size PPO update and fails where a build splits a sum. With the timed choice,
collection and evaluation run on one thread.
"""

from __future__ import annotations

import contextlib
import os
import statistics
import time
from collections import deque
from collections.abc import Iterator

import torch

AUTO = 0
"""``torch_threads`` value that asks for the timed choice."""


class ThreadChooser:
    """The thread count for each update (``with chooser.update(): ...``)."""

    def __init__(self, torch_threads: int, probes: int = 3, probe_every: int = 200,
                 cores: int | None = None):
        if cores is None:
            cores = os.cpu_count() or 1
        if torch_threads == AUTO:
            self.options = [1, 2] if cores >= 2 else [1]
        else:
            self.options = [torch_threads]
        self.outside = self.options[0]
        """The count outside updates: collection and evaluation."""
        self.probes, self.probe_every = probes, probe_every
        self.times: dict[int, deque[float]] = {n: deque(maxlen=probes) for n in self.options}
        self._chosen = 0
        self._warm: set[int] = set()

    @property
    def most(self) -> int:
        """The largest count it may use (for the CPU clock: more than 1 is other threads)."""
        return max(self.options)

    @contextlib.contextmanager
    def update(self) -> Iterator[int]:
        """Around one update: torch's thread count set to the choice (yielded), the update
        timed, and the count outside updates set back."""
        n = self._next()
        torch.set_num_threads(n)
        start = time.perf_counter()
        try:
            yield n
        finally:
            self.record(n, time.perf_counter() - start)
            torch.set_num_threads(self.outside)

    def _next(self) -> int:
        if len(self.options) == 1:
            return self.options[0]
        under = [n for n in self.options if len(self.times[n]) < self.probes]
        if under:  # timed too few times since the start or the last probe: the least timed
            # (its warm-up update counted), so the first updates alternate
            return min(under, key=lambda n: (len(self.times[n]) + (n in self._warm), n))
        best = min(self.options, key=lambda n: statistics.median(self.times[n]))
        self._chosen += 1
        if self._chosen % self.probe_every == 0:
            for n in self.options:
                if n != best:
                    self.times[n].clear()  # time it again from the next update on
        return best

    def record(self, n: int, seconds: float) -> None:
        """The time of an update made with ``n`` threads; the first one with each count
        (which starts torch's thread pool) is not counted."""
        if n in self._warm:
            self.times[n].append(seconds)
        else:
            self._warm.add(n)
