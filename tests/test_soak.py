"""A soak of the local sweep under faults (slow; docs/reliability.md records a run's
figures): 200 short trials on 2 workers, a worker SIGKILLed every 20 finished trials, one
trial in ten raising. Every trial ends complete or recorded as failed with its traceback,
none twice, and a rerun repeats none of the complete ones."""

from __future__ import annotations

import json
import os
import random
import signal
import sys
import threading
import time
from pathlib import Path

import pytest

from rlfoundations.experiments.sweep import TRACEBACK_FILE, make_jobs, run_jobs
from rlfoundations.runs import read_progress

# raises after 300 steps of an env's life: in episode 31 of its 10-step episodes, and again
# 300 steps after a resume (a new env), so that a budget of 100 episodes always fails
RAISING = "tests.faulty_envs:Raising-v0"
TRIALS, SEEDS, KILL_EVERY, EPISODES = 200, 20, 20, 40


def _workers() -> list[int]:
    """This process's sweep workers (spawned: ``spawn_main`` in their command line; not
    multiprocessing's resource tracker)."""
    pids = []
    for task in Path(f"/proc/{os.getpid()}/task").iterdir():
        for pid in (task / "children").read_text().split():
            try:
                if b"spawn_main" in Path(f"/proc/{pid}/cmdline").read_bytes():
                    pids.append(int(pid))
            except OSError:
                pass
    return pids


class _Killer(threading.Thread):
    """SIGKILL of one worker each time KILL_EVERY more trials have finished (at 10, 30,
    ..., 190: mid-sweep each time), while the sweep runs in the main thread."""

    def __init__(self, out: Path) -> None:
        super().__init__(daemon=True)
        self.out, self.kills, self.done = out, 0, threading.Event()
        self.rng = random.Random(0)

    def finished(self) -> int:
        try:
            return len(json.loads((self.out / "sweep.json").read_text())["results"])
        except (OSError, ValueError):  # not written yet
            return 0

    def run(self) -> None:
        while not self.done.wait(0.1):
            if self.finished() >= KILL_EVERY * self.kills + KILL_EVERY // 2:
                if self.kills < TRIALS // KILL_EVERY and (pids := _workers()):
                    os.kill(self.rng.choice(pids), signal.SIGKILL)
                    self.kills += 1


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_a_sweep_of_200_trials_under_kills_and_failures_loses_nothing(tmp_path):
    configs = [{"env": "CartPole-v1", "gamma": round(0.99 - k / 1000, 3),
                "episodes": EPISODES} for k in range(9)]
    configs.append({"env": RAISING, "gamma": 0.99, "episodes": 100})  # one in ten raises
    jobs = make_jobs("reinforce", configs, range(SEEDS), tmp_path,
                     common={"eval_every": 0, "eval_episodes": 2, "checkpoint_every": 5})
    assert len(jobs) == TRIALS
    killer = _Killer(tmp_path)
    killer.start()
    t0 = time.monotonic()
    try:
        results = run_jobs(jobs, tmp_path, workers=2, progress=False)
    finally:
        killer.done.set()
        killer.join()
    wall = time.monotonic() - t0
    assert killer.kills == TRIALS // KILL_EVERY
    assert len(results) == TRIALS
    assert len({(r["label"], r["seed"]) for r in results}) == TRIALS  # none twice
    failed = [r for r in results if r["status"] == "failed"]
    assert {r["label"] for r in failed} == {f"env={RAISING},gamma=0.99,episodes=100"}
    assert len(failed) == TRIALS // 10
    for r in failed:  # the trial's own error, with its traceback
        assert r["error"].startswith("RuntimeError: the simulator lost its state")
        tb = (Path(r["run_dir"]) / TRACEBACK_FILE).read_text()
        assert "Traceback" in tb and "lost its state" in tb
    complete = [r for r in results if r["status"] == "ok"]
    assert len(complete) == TRIALS - len(failed)
    for r in complete:  # every episode logged once, killed and resumed or not
        run = Path(r["run_dir"])
        assert [e["episode"] for e in read_progress(run, "episode")] == list(
            range(1, EPISODES + 1))
        summary = json.loads((run / "summary.json").read_text())
        assert summary["episodes"] == EPISODES and "saving" not in summary
    stamps = {r["run_dir"]: (Path(r["run_dir"]) / "summary.json").stat().st_mtime_ns
              for r in complete}
    t1 = time.monotonic()
    again = run_jobs(jobs, tmp_path, workers=2, progress=False)
    rerun_wall = time.monotonic() - t1
    assert [r["status"] for r in again] == [r["status"] for r in results]  # failed: again
    assert stamps == {run: (Path(run) / "summary.json").stat().st_mtime_ns for run in stamps}
    print(f"\nsoak: {TRIALS} trials on 2 workers, {len(failed)} failed (raising), "
          f"{killer.kills} workers killed, {len(complete)} complete, no duplicate; "
          f"{wall:.0f} s, rerun {rerun_wall:.0f} s (ran the {len(failed)} failed again)")
