"""How many torch threads an update gets: fixed, or chosen by timing the updates themselves.

Why by timing: two threads run a 256-256 network's minibatch matmuls faster on two idle
cores, but with another busy process on the second core the same update can take more than
twice as long as with one thread: OpenMP's threads spin while they wait for each other
(docs/benchmarks.md has the figures). Which count is faster depends on what else the
machine runs, and that changes during a run, so with ``torch_threads="auto"`` the trainer
measures: it alternates 1 and 2 threads over the first updates, keeps the faster by the
median time, and every ``probe_every`` updates times the other again for ``probes``
updates. It switches only when the other count is faster by more than ``margin`` (5%):
two counts whose times are within noise of each other do not flip-flop. The count in use
is judged by the median of its last ``window`` updates (15), the probed one by its
``probes`` (3): two slow updates in a row, as a shared machine's other jobs make now and
then (and make more often at two threads, which wait for the slower core), do not switch
a SAC run to its slower count for the hundreds of updates until the next probe.

The count must change the speed only. With this torch build one and two threads give the
same numbers bit for bit (the matmuls are split between the threads by rows and batch
entries, each sum still made by one thread in one order), but a build could split a sum:
so before it offers two threads, the chooser runs the kernels of an update (linear layers
and the stacked ``baddbmm`` of the fast PPO path, forward and backward) at one and at two
threads and compares the bytes (:func:`bit_identical_across_threads`). Where they differ it
keeps one thread and says so in ``note`` (the run's summary records it).
``tests/test_threads.py`` also checks whole HalfCheetah updates. The algorithm holds the
trainer's chooser and times its own learning with it (``learning(chooser)``): an on-policy
update, or an off-policy round of gradient steps, which interleave with collection inside
one trainer batch. Collection and evaluation run on one thread.
"""

from __future__ import annotations

import contextlib
import functools
import os
import statistics
import time
from collections import deque
from collections.abc import Iterator
from typing import Literal

import torch

AUTO: Literal["auto"] = "auto"
"""``torch_threads`` value that asks for the timed choice."""


@functools.cache
def bit_identical_across_threads(counts: tuple[int, ...] = (1, 2)) -> bool:
    """Whether the kernels of an update give the same bytes at each thread count in
    ``counts``: a 2048-row forward of a 17-256-256-1 MLP (values of a rollout), a 64-row
    forward and backward of it (a minibatch), and the stacked layer of the fast PPO path,
    ``baddbmm`` of (2, 64, 256) by (2, 256, 256), forward and backward. Once per process."""
    results = []
    before = torch.get_num_threads()
    try:
        for n in counts:
            torch.set_num_threads(n)
            results.append(_update_kernels())
    finally:
        torch.set_num_threads(before)
    return all(r == results[0] for r in results[1:])


def _update_kernels() -> bytes:
    g = torch.Generator().manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(17, 256), torch.nn.Tanh(),
                              torch.nn.Linear(256, 256), torch.nn.ReLU(),
                              torch.nn.Linear(256, 1))
    with torch.no_grad():
        for p in net.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.1)
    out = [net(torch.randn(2048, 17, generator=g)).detach()]
    net(torch.randn(64, 17, generator=g)).square().sum().backward()
    out += [p.grad for p in net.parameters() if p.grad is not None]
    w = (torch.randn(2, 256, 256, generator=g) * 0.05).requires_grad_()
    h = torch.randn(2, 64, 256, generator=g).requires_grad_()
    b = torch.randn(2, 1, 256, generator=g)
    y = torch.tanh(torch.baddbmm(b, h, w))
    y.square().sum().backward()
    out += [y.detach(), w.grad, h.grad]
    return b"".join(t.contiguous().numpy().tobytes() for t in out if t is not None)


class ThreadChooser:
    """The thread count for each update (``with chooser.update(): ...``)."""

    def __init__(self, torch_threads: int | Literal["auto"], probes: int = 3,
                 probe_every: int = 200, margin: float = 0.05, cores: int | None = None,
                 window: int = 15):
        if cores is None:
            cores = os.cpu_count() or 1
        self.note = ""
        """Why the timed choice has fewer counts than cores allow ("" where it has not)."""
        if torch_threads == AUTO:
            self.options = [1, 2] if cores >= 2 else [1]
            if len(self.options) > 1 and not bit_identical_across_threads(tuple(self.options)):
                self.options = [1]
                self.note = ("one thread: one and two threads give different numbers with "
                             "this torch build")
        else:
            self.options = [int(torch_threads)]
        self.between_updates = self.options[0]
        """The count outside updates: collection and evaluation."""
        self.probes, self.probe_every, self.margin = probes, probe_every, margin
        self.times: dict[int, deque[float]] = {n: deque(maxlen=max(window, probes))
                                               for n in self.options}
        self._chosen = 0
        self._interval = probe_every  # choices until the next probe (doubles, see _next)
        self._probed_for: int | None = None  # the choice when the last probe began
        self._current: int | None = None
        self._warm: set[int] = set()
        self.used: dict[str, int] = {}
        """Updates made with each count, by count (the trainer's RunState holds this dict)."""

    @property
    def max_threads(self) -> int:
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
            self.used[str(n)] = self.used.get(str(n), 0) + 1
            torch.set_num_threads(self.between_updates)

    def _next(self) -> int:
        if len(self.options) == 1:
            return self.options[0]
        under = [n for n in self.options if len(self.times[n]) < self.probes
                 and not self._hopeless(n)]
        if under:  # timed too few times since the start or the last probe: the least timed
            # (its warm-up update counted), so the first updates alternate
            return min(under, key=lambda n: (len(self.times[n]) + (n in self._warm), n))
        best = self._faster()
        self._chosen += 1
        if self._chosen >= self._interval:
            # a probe that changed nothing doubles the wait for the next one (up to 16x):
            # on a loaded machine two threads can be 20x slower, and each probe pays that
            same = best == self._probed_for
            self._interval = min(2 * self._interval, 16 * self.probe_every) if same \
                else self.probe_every
            self._chosen, self._probed_for = 0, best
            for n in self.options:
                if n != best:
                    self.times[n].clear()  # time it again from the next update on
        return best

    def _hopeless(self, n: int) -> bool:
        """A re-probe of ``n`` stops at its first timing when that is over twice the
        current choice's median: more of them would only cost more."""
        current = self._current
        return (current is not None and current != n and len(self.times[n]) > 0
                and len(self.times[current]) > 0
                and min(self.times[n]) > 2.0 * statistics.median(self.times[current]))

    def _faster(self) -> int:
        """The count with the least median time; the current one stays unless another is
        faster by more than ``margin``."""
        median = {n: statistics.median(self.times[n]) for n in self.options}
        best = min(self.options, key=lambda n: median[n])
        current = self._current
        if current is not None and median[best] > (1.0 - self.margin) * median[current]:
            best = current
        self._current = best
        return best

    def record(self, n: int, seconds: float) -> None:
        """The time of an update made with ``n`` threads; the first one with each count
        (which starts torch's thread pool) is not counted."""
        if n in self._warm:
            self.times[n].append(seconds)
        else:
            self._warm.add(n)


def learning(chooser: ThreadChooser | None) -> contextlib.AbstractContextManager:
    """``chooser.update()``, or nothing for an algorithm used without a trainer."""
    return contextlib.nullcontext() if chooser is None else chooser.update()
