"""rlf report: the rliable metrics by hand and against rliable itself, the bootstrap
stratified by task, runs found, grouped and normalized, bad input one line."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from rlfoundations.cli import main
from rlfoundations.experiments import report as rp


def test_metrics_worked_by_hand():
    tasks = [np.array([0.0, 0.5, 1.5, 2.0]), np.array([3.0, 4.0, 5.0, 6.0])]
    # all eight scores sorted: 0 .5 1.5 2 3 4 5 6; the middle four: 1.5 2 3 4
    assert float(rp.iqm(tasks)[0]) == pytest.approx(2.625)
    assert float(rp.mean(tasks)[0]) == pytest.approx((1.0 + 4.5) / 2)
    assert float(rp.median(tasks)[0]) == pytest.approx((1.0 + 4.5) / 2)
    # min(x, 1): 0 .5 1 1 | 1 1 1 1 -> mean 6.5 / 8
    assert float(rp.optimality_gap(tasks)[0]) == pytest.approx(1 - 6.5 / 8)
    # (1,1) a tie, (1,0) (2,1) (2,0) wins: 3.5 / 4; the second task: 0 of 1
    x, y = [np.array([1.0, 2.0]), np.array([0.0])], [np.array([1.0, 0.0]), np.array([1.0])]
    assert float(rp.probability_of_improvement(x, y)[0]) == pytest.approx((0.875 + 0) / 2)
    prof = rp.profile([np.array([0.0, 1.0]), np.array([2.0, 2.0, 2.0, -1.0])],
                      np.array([-2.0, 0.5, 3.0]))
    assert prof[0].tolist() == pytest.approx([1.0, (0.5 + 0.75) / 2, 0.0])


def test_the_bootstrap_is_stratified_by_task():
    """Task A's runs all score 0, task B's all 1: a resample within each task keeps the mean
    over tasks at 0.5 exactly; pooling the runs across tasks would not."""
    tasks = [np.zeros(5), np.ones(3)]
    point, lo, hi = rp.interval(rp.mean, tasks, reps=500)
    assert point == lo == hi == 0.5
    point, lo, hi = rp.interval(rp.iqm, [np.arange(10.0)], reps=2000)
    assert lo < point < hi  # and a real spread where there is one


def _rliable():
    try:
        from rliable import library, metrics
    except Exception:  # not installed, or broken (rliable 1.2 under pandas 3)
        pytest.skip("rliable is not importable")
    return library, metrics


@pytest.mark.filterwarnings("ignore::FutureWarning")  # arch, on how rliable seeds it
def test_numbers_agree_with_rliable():
    library, metrics = _rliable()
    rng = np.random.default_rng(3)
    x = rng.normal(0.6, 0.3, size=(10, 3))  # (runs, tasks), as rliable takes them
    y = rng.normal(0.4, 0.3, size=(10, 3))
    xs, ys = list(x.T), list(y.T)
    ours = {"iqm": rp.iqm, "median": rp.median, "mean": rp.mean,
            "optimality_gap": rp.optimality_gap}
    theirs = {"iqm": metrics.aggregate_iqm, "median": metrics.aggregate_median,
              "mean": metrics.aggregate_mean, "optimality_gap": metrics.aggregate_optimality_gap}
    reps = 2000
    state = np.random.RandomState(0)  # noqa: NPY002  (the generator rliable takes)
    _, cis = library.get_interval_estimates(
        {"x": x}, lambda s: np.array([theirs[name](s) for name in ours]), reps=reps,
        random_state=state)
    for i, name in enumerate(ours):
        assert float(ours[name](xs)[0]) == pytest.approx(float(theirs[name](x)), abs=1e-12)
        _, lo, hi = rp.interval(ours[name], xs, reps=5 * reps)
        width = cis["x"][1, i] - cis["x"][0, i]  # the intervals: within the bootstrap's noise
        assert abs(lo - cis["x"][0, i]) < 0.1 * width and abs(hi - cis["x"][1, i]) < 0.1 * width
    assert float(rp.probability_of_improvement(xs, ys)[0]) == pytest.approx(
        float(metrics.probability_of_improvement(x, y)), abs=1e-12)
    # rliable's is slow here (a Mann-Whitney test per task and resample): fewer resamples
    _, cis = library.get_interval_estimates({"xy": [x, y]}, lambda a, b: np.array(
        [metrics.probability_of_improvement(a, b)]), reps=400, random_state=state)
    _, lo, hi = rp.interval(rp.probability_of_improvement, xs, ys, reps=5000)
    width = cis["xy"][1, 0] - cis["xy"][0, 0]
    assert abs(lo - cis["xy"][0, 0]) < 0.15 * width and abs(hi - cis["xy"][1, 0]) < 0.15 * width
    taus = np.linspace(-0.5, 1.5, 21)
    profiles, _ = library.create_performance_profile({"x": x}, taus, reps=2)
    assert rp.profile(xs, taus)[0] == pytest.approx(profiles["x"], abs=1e-12)


def _run(root: Path, algo: str, env: str, seed: int, evals: list[float], **summary) -> Path:
    run = root / f"{algo}-{env}-s{seed}"
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"algo": algo, "env": env, "seed": seed}))
    (run / "summary.json").write_text(json.dumps({"final_eval_mean": evals[-1], **summary}))
    rows = ["kind,env_steps,wall_s,episode,return,length,eval_mean"] + [
        f"eval,{i},{i},,,,{v}" for i, v in enumerate(evals)]
    (run / "progress.csv").write_text("\n".join(rows) + "\n")
    return run


def test_runs_are_found_grouped_and_normalized(tmp_path, capsys):
    for seed, v in enumerate([100.0, 300.0, 500.0]):
        _run(tmp_path / "a", "ppo", "CartPole-v1", seed, [0.0, v])
    for seed, v in enumerate([-1207.555, -172.225]):
        _run(tmp_path / "a", "ppo", "Pendulum-v1", seed, [v, v])
    _run(tmp_path / "a", "ppo", "Pendulum-v1", 9, [0.0], interrupted=True)
    for seed in range(2):
        _run(tmp_path / "b", "a2c", "CartPole-v1", seed, [23.68, 23.68])
        _run(tmp_path / "b", "a2c", "Pendulum-v1", seed, [-1207.555, -1207.555])
    refs = rp.references()
    r = rp.report([str(tmp_path / "a"), f"base={tmp_path / 'b'}"], reps=200,
                  plot=tmp_path / "p.png")
    assert list(r.groups) == ["ppo", "base"] and r.envs == ["CartPole-v1", "Pendulum-v1"]
    assert r.groups["ppo"]["runs_by_env"] == {"CartPole-v1": 3, "Pendulum-v1": 2}
    assert len(r.skipped) == 1 and "interrupted" in r.skipped[0]
    cart = [(v - refs["CartPole-v1"]["random"]) / (500 - refs["CartPole-v1"]["random"])
            for v in (100.0, 300.0, 500.0)]
    assert r.groups["ppo"]["mean"][0] == pytest.approx((np.mean(cart) + 0.5) / 2)
    assert r.groups["base"]["mean"][0] == pytest.approx(0.0, abs=1e-9)  # random: 0
    assert r.comparisons["ppo > base"]["probability_of_improvement"][0] > 0.5
    assert (tmp_path / "p.png").stat().st_size > 0
    # --last 2 averages the last two evaluations
    r2 = rp.report([str(tmp_path / "a")], last=2, normalize=False, reps=10)
    assert r2.groups["ppo"]["raw_mean_by_env"]["CartPole-v1"] == pytest.approx(150.0)
    # the CLI: a table, report.json and profiles.png
    out = tmp_path / "rep"
    assert main(["report", str(tmp_path / "a"), str(tmp_path / "b"), "--reps", "50",
                 "--out", str(out)]) == 0
    assert "P(ppo > a2c)" in capsys.readouterr().out
    assert json.loads((out / "report.json").read_text())["groups"]["a2c"]["runs"] == 4
    assert (out / "profiles.png").is_file()


def test_bad_input_is_one_line(tmp_path, capsys):
    _run(tmp_path / "c", "ppo", "Nowhere-v0", 0, [1.0])
    (tmp_path / "empty").mkdir()
    for argv, words in ((["report", str(tmp_path / "empty")], "no run directory"),
                        (["report", str(tmp_path / "missing")], "no such"),
                        (["report", str(tmp_path / "c")], "no reference scores for Nowhere-v0"),
                        (["report", str(tmp_path / "c"), "--no-normalize", "--baseline", "x"],
                         "--baseline 'x' is not a group")):
        assert main([*argv, "--out", str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and words in err, err
