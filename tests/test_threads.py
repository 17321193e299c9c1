"""The thread count of the updates: the timed choice, and the numbers it must not change."""

from __future__ import annotations

import hashlib
from collections import Counter

import pytest
import torch

from rlfoundations import threads
from rlfoundations.threads import AUTO, ThreadChooser
from rlfoundations.trainer import Trainer, settings_for


def drive(chooser: ThreadChooser, cost: dict[int, float], updates: int) -> list[int]:
    """The counts chosen for ``updates`` updates whose time is ``cost[n]``."""
    chosen = []
    for _ in range(updates):
        n = chooser._next()
        chooser.record(n, cost[n])
        chosen.append(n)
    return chosen


def test_it_alternates_then_keeps_the_faster_and_probes_the_other_again():
    chooser = ThreadChooser(AUTO, probes=2, probe_every=5, cores=2)
    cost = {1: 1.0, 2: 0.5}
    first = drive(chooser, cost, 6)
    assert first == [1, 2, 1, 2, 1, 2]  # the first of each (thread pool start) not counted
    middle = drive(chooser, cost, 4)
    assert middle == [2, 2, 2, 2]
    # the machine changes: now one thread is faster; the probe after 5 choices finds it
    cost = {1: 0.4, 2: 0.9}
    later = drive(chooser, cost, 8)
    assert later[0] == 2  # the fifth choice since both were timed, then the probe:
    assert later[1:3] == [1, 1]  # the other count for probes=2 updates
    assert later[3:] == [1] * 5  # its median beats two threads' (now stale) 0.5
    assert Counter(first + middle + later) == {1: 10, 2: 8}


def test_probes_of_a_much_slower_count_stop_early_and_come_less_often():
    """On a loaded machine two threads can be 20x slower: a re-probe stops at its first
    timing, and each probe that changes nothing doubles the wait (up to 16x); a count that
    becomes faster is still found."""
    chooser = ThreadChooser(AUTO, probes=3, probe_every=10, cores=2)
    chosen = drive(chooser, {1: 1.0, 2: 20.0}, 1000)
    # the start: 4 of each (one warm-up); then 1 a probe at 10, 20, 40, 80, 160, 160, ...
    assert 4 + 5 <= chosen.count(2) <= 4 + 12  # every 10 choices, 3 each: about 300
    later = drive(chooser, {1: 1.0, 2: 0.3}, 200)
    assert later[-50:] == [2] * 50


def test_a_fixed_count_or_one_core_leaves_nothing_to_choose():
    assert set(drive(ThreadChooser(3), {3: 1.0}, 5)) == {3}
    assert ThreadChooser(3).between_updates == 3
    one_core = ThreadChooser(AUTO, cores=1)
    assert one_core.options == [1] and one_core.max_threads == 1


def test_counts_within_the_margin_do_not_flip_flop():
    """Once a count is chosen, the other must be faster by more than the margin (5%) to be
    taken: times that differ by noise keep the choice."""
    chooser = ThreadChooser(AUTO, probes=3, cores=2)

    def timed(one: float, two: float) -> int:
        for n, seconds in ((1, one), (2, two)):
            chooser.times[n].clear()
            chooser.times[n].extend([seconds] * 3)
        return chooser._faster()

    assert timed(1.0, 0.9) == 2
    assert timed(0.96, 1.0) == 2  # one thread 4% faster: within the margin, no switch
    assert timed(0.94, 1.0) == 1  # 6% faster: taken
    assert timed(1.0, 0.97) == 1  # and now two threads must beat it by 5% in turn
    assert timed(1.0, 0.9) == 2


def test_two_slow_updates_in_a_row_do_not_switch_the_count():
    """The count in use is judged over its last 15 updates, the probed one over its 3: a
    shared machine's passing slowness does not switch, a lasting one does."""
    chooser = ThreadChooser(AUTO, probes=3, cores=2)
    chooser._current = 2
    chooser.times[2].extend([0.6] * 13 + [1.5, 1.5])  # two threads; two slow updates last
    chooser.times[1].extend([1.0] * 3)  # the probe of one thread
    assert chooser._faster() == 2
    chooser.times[2].extend([1.5] * 6)  # slow for most of the window now
    assert chooser._faster() == 1


def test_two_threads_are_offered_only_where_they_give_the_same_numbers(monkeypatch):
    assert threads.bit_identical_across_threads((1, 1))  # a count against itself
    monkeypatch.setattr(threads, "bit_identical_across_threads", lambda counts: False)
    chooser = ThreadChooser(AUTO, cores=2)
    assert chooser.options == [1] and "different numbers" in chooser.note
    monkeypatch.setattr(threads, "bit_identical_across_threads", lambda counts: True)
    assert ThreadChooser(AUTO, cores=2).options == [1, 2]
    assert ThreadChooser(AUTO, cores=2).note == ""


def test_the_kernel_check_sees_a_difference_between_counts(monkeypatch):
    """bit_identical_across_threads compares what each count computed: a count whose
    kernels round differently (simulated) is found."""
    calls = iter([b"a", b"b"])
    monkeypatch.setattr(threads, "_update_kernels", lambda: next(calls))
    threads.bit_identical_across_threads.cache_clear()
    try:
        assert not threads.bit_identical_across_threads((1, 2))
    finally:
        threads.bit_identical_across_threads.cache_clear()


def test_update_sets_the_count_and_puts_it_back():
    chooser = ThreadChooser(AUTO, probes=1, cores=2)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        seen = []
        for _ in range(4):
            with chooser.update() as n:
                seen.append((n, torch.get_num_threads()))
            assert torch.get_num_threads() == 1
        assert seen == [(1, 1), (2, 2), (1, 1), (2, 2)]
    finally:
        torch.set_num_threads(before)


def params_hash(trainer: Trainer) -> str:
    h = hashlib.sha256()
    for m in trainer.agent.modules().values():
        for v in m.state_dict().values():
            h.update(v.numpy().tobytes())
    return h.hexdigest()


def test_halfcheetah_updates_are_the_same_bit_for_bit_at_any_thread_count():
    """The preset's 256-256 update with advantages recomputed each epoch, four rollouts at
    one thread, and at the timed choice (one and two threads, alternating): the parameters
    after them are equal bytes."""
    pytest.importorskip("mujoco")
    before = torch.get_num_threads()
    hashes, used = [], {}
    try:
        for n in (1, AUTO):
            s = settings_for("ppo", env="HalfCheetah-v5", total_timesteps=3 * 512,
                             n_epochs=2, eval_every=0, eval_episodes=1, save=False, quiet=True,
                             torch_threads=n)
            trainer = Trainer(s)
            summary = trainer.run()
            hashes.append(params_hash(trainer))
            used = summary["updates_by_torch_threads"]
    finally:
        torch.set_num_threads(before)
    assert hashes[0] == hashes[1]
    assert used == ({"1": 2, "2": 2} if ThreadChooser(AUTO).max_threads == 2 else {"1": 4})


def test_a_sweep_job_gets_one_thread_unless_its_settings_say(tmp_path):
    """The HalfCheetah-v5 preset asks for the timed choice; a sweep runs a job per core, so
    each of its jobs takes one thread, or what the sweep's own settings give."""
    pytest.importorskip("mujoco")
    from rlfoundations.experiments.sweep import Job, _run_job
    from rlfoundations.runs import read_json

    before = torch.get_num_threads()
    try:
        for settings, want in (({}, 1), ({"torch_threads": 2}, 2)):
            job = Job("ppo", {"env": "HalfCheetah-v5", "total_timesteps": 512, "n_epochs": 1,
                              "eval_every": 0, "eval_episodes": 1, **settings},
                      "x", 0, str(tmp_path / str(want)))
            result = _run_job(job)
            assert result["status"] == "ok"
            assert read_json(tmp_path / str(want) / "config.json")["torch_threads"] == want
            assert result["updates_by_torch_threads"] == {str(want): 1}
    finally:
        torch.set_num_threads(before)


def test_torch_threads_takes_a_count_or_auto():
    assert settings_for("ppo", env="HalfCheetah-v5").torch_threads == AUTO
    assert settings_for("ppo", torch_threads=2).torch_threads == 2
    with pytest.raises(ValueError, match="setting 'torch_threads': input should be greater"):
        settings_for("ppo", torch_threads=0)
    with pytest.raises((TypeError, ValueError), match="'torch_threads'"):
        settings_for("ppo", torch_threads="two")
