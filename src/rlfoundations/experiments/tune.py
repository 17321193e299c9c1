"""Hyperparameter tuning on Optuna: a study of trials, each a few ``train()`` runs, run by
the sweep's machinery (local worker processes, or Ray tasks), the best trial written out as
a preset.

    sampler   TPE by default (Optuna's Tree-structured Parzen Estimator, with the constant
              liar for trials in parallel); random, qmc, gp or cmaes by name
    pruner    median (a trial whose evaluation is below the median of the earlier trials'
              at the same point stops) or halving (successive halving), fed by the run's
              periodic evaluations (``Trainer.on_eval``); none
    space     per algorithm, as data (``presets/search_spaces.json``; ``--space FILE``):
              {"lr": {"low": 1e-5, "high": 1e-2, "log": true}, "n_epochs": {"choices": [5,
              10]}, ...}; a choice may be a list ([64, 64]: a network's hidden sizes)
    objective the mean of the last ``last`` deterministic evaluations of a run
              (progress.csv's eval rows), averaged over the trial's ``seeds`` seeds (the
              same seeds 0..seeds-1 for every trial: common random numbers)

Why processes and not Optuna's ``n_jobs`` threads: a trial is Python that holds the GIL
(the env steps, the rollout), so threads take turns; the sweep's worker processes do not.
Why the sweep's loop and not Ray Tune's OptunaSearch: one loop for both backends, whose
fault tolerance (a failed or killed trial is a result, not the end) and file transport (every
run lands under ``out``, whatever node ran it) are tested already; Ray Tune would bring its
own trial folders, checkpoints and resume logic beside ours.

Resumable: the study lives in ``out/study.db`` (SQLite). A tune killed and started again
with the same command loads it: finished trials (complete, pruned, failed) are kept and not
run again, a trial that was running when it was killed is recorded as failed with
``interrupted`` and its parameters are queued, so the rerun trains it again (as a new trial
number); ``trials`` counts the study's finished trials, so the rerun stops at the same
total. A trial's seeds run as separate jobs (in parallel); the pruner watches the first
seed's evaluations, and the other seeds stop at their next evaluation once the trial is
pruned. Pruning reads and writes the study's file: on Ray, only where a task's node sees
the driver's ``out`` (one machine, or a shared file system); elsewhere trials run to their
end unpruned.

A diverged run (non-finite loss) or one that raises is a failed trial (its error in the
table), and the study goes on.

Files in ``out``: study.db, trials.csv (every trial: state, objective, parameters, error),
best.json (a preset ``rlf train ALGO --env ENV --preset best.json`` accepts: the base preset,
the ``--set`` values, the budget and the best trial's parameters), importances.json
(Optuna's parameter importances, PED-ANOVA), history.png (the objective of every trial and
the best so far), tune.json (the summary, with the tuner's own time against the trials'
training time), sweep.json and one run directory per trial and seed (trialNNNN/seedS).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
import warnings
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Literal

from rlfoundations.experiments.sweep import RESERVED, Job, check_ray_address, run_jobs, status_of
from rlfoundations.runs import atomic_write, read_progress, write_json
from rlfoundations.settings import (
    Count,
    Seed,
    TrainSettings,
    check,
    load_preset,
    settings_class,
    validate,
)

STUDY_NAME = "rlf-tune"
# set by the tuner for every run: not parameters of a search space
NOT_SEARCHED = (*RESERVED, "env", "preset", "overwrite", "save", "eval_every", "eval_episodes",
                "total_timesteps", "episodes", "stop_when_solved", "target", "checkpoint_every",
                "checkpoint_every_s", "tensorboard", "runs_root")
SAMPLERS = ("tpe", "random", "qmc", "gp", "cmaes")
PRUNERS = ("median", "halving", "none")
TABLES_EVERY_S = 30.0


@dataclass
class TuneSettings:
    """What to tune, for how long, and how (the Python API's and ``rlf tune``'s settings)."""

    algo: str = "ppo"
    env: str = "CartPole-v1"
    trials: Count = 20
    budget: Count | None = None  # per run, in the algorithm's unit (default: the preset's)
    seeds: Count = 1  # per trial
    last: Count = 3  # objective: the mean of the last evaluations
    eval_every: Count | None = None  # env steps (default: a tenth of the budget)
    eval_episodes: Count | None = None
    sampler: str = "tpe"
    pruner: str = "median"
    space: str | None = None
    set: dict[str, Any] = field(default_factory=dict)
    preset: str | None = None
    workers: Count = 2
    backend: Literal["local", "ray"] = "local"
    ray_address: str | None = None
    out: str | None = None  # default: tunes/ALGO-ENV
    seed: Seed = 0  # the sampler's
    timeout: float | None = None  # seconds: no new trial starts after them


# ------------------------------------------------------------------ search spaces
def builtin_space(algo: str) -> dict[str, dict]:
    path = resources.files("rlfoundations") / "presets" / "search_spaces.json"
    spaces = json.loads(path.read_text())
    if algo not in spaces:
        raise ValueError(f"no built-in search space for {algo!r} ({', '.join(spaces)}); give "
                         "one with --space FILE")
    return spaces[algo]


def load_space(algo: str, path: str | None) -> dict[str, dict]:
    """The search space of ``algo`` (the built-in one, or the JSON file ``path``), every
    parameter checked: a setting of the algorithm that a tune may vary, with valid values."""
    if path is None:
        return check_space(algo, builtin_space(algo), f"built-in {algo} search space")
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"search space {path}: no such file")
    try:
        space = json.loads(p.read_bytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"search space {path}: not valid JSON ({exc})") from None
    if isinstance(space, dict) and algo in space and isinstance(space[algo], dict):
        space = space[algo]  # a file of spaces per algorithm, like the built-in one
    return check_space(algo, space, f"search space {path}")


def check_space(algo: str, space: Any, where: str) -> dict[str, dict]:
    """ValueError (one line) for an unknown parameter, one the tuner sets itself, or a range
    or choice the setting does not accept."""
    cls = settings_class(algo)
    if not isinstance(space, dict) or not space:
        raise ValueError(f"{where}: expected a JSON object of parameters, e.g. "
                         '{"lr": {"low": 1e-5, "high": 1e-2, "log": true}}')
    names = {f.name for f in dataclasses.fields(cls)}
    checked: dict[str, dict] = {}
    for name, spec in space.items():
        if name not in names:
            raise ValueError(f"{where}: unknown parameter {name!r} for {algo}; valid: "
                             f"{', '.join(sorted(names - set(NOT_SEARCHED)))}")
        if name in NOT_SEARCHED:
            raise ValueError(f"{where}: parameter {name!r} is set by the tuner (--budget, "
                             "--eval-every, ...), it cannot be searched")
        if not isinstance(spec, dict):
            raise ValueError(f"{where}: parameter {name!r}: expected {{\"choices\": [...]}} or "
                             '{"low": L, "high": H, "log": false}')
        if "choices" in spec:
            if set(spec) != {"choices"} or not isinstance(spec["choices"], list) or not (
                    spec["choices"]):
                raise ValueError(f"{where}: parameter {name!r}: \"choices\" takes a non-empty "
                                 "list, and nothing beside it")
            values = spec["choices"]
        else:
            extra = sorted(set(spec) - {"low", "high", "log", "int"})
            if extra or "low" not in spec or "high" not in spec:
                raise ValueError(f"{where}: parameter {name!r}: a range is {{\"low\": L, "
                                 f"\"high\": H, \"log\": false}}" + (
                                     f" (unknown key {extra[0]!r})" if extra else ""))
            low, high = spec["low"], spec["high"]
            if not all(isinstance(v, int | float) and not isinstance(v, bool)
                       for v in (low, high)) or not low < high:
                raise ValueError(f"{where}: parameter {name!r}: low and high must be numbers "
                                 f"with low < high (got {low!r}, {high!r})")
            if spec.get("log") and low <= 0:
                raise ValueError(f"{where}: parameter {name!r}: a log range needs low > 0")
            values = [low, high]
        for v in values:
            validate(cls, {name: v}, f"{where}: parameter {name!r}", cross=False)
        if "choices" not in spec:  # an integer range only for a setting that is an integer
            spec = {**spec, "int": isinstance(spec["low"], int) and isinstance(
                spec["high"], int) and not _takes(cls, name, spec["low"] + 0.5)}
            checked[name] = spec
    return {**space, **checked}


def _takes(cls: type, name: str, value: float) -> bool:
    try:
        validate(cls, {name: value}, "", cross=False)
    except (TypeError, ValueError):
        return False
    return True


def _suggest(trial, name: str, spec: dict):
    """One parameter's value for ``trial``; list choices travel through Optuna as JSON
    text (its categorical values must be scalars)."""
    if "choices" in spec:
        choices = [json.dumps(c) if isinstance(c, list) else c for c in spec["choices"]]
        value = trial.suggest_categorical(name, choices)
        return json.loads(value) if isinstance(value, str) and value.startswith("[") else value
    low, high, log = spec["low"], spec["high"], bool(spec.get("log", False))
    if spec.get("int"):
        return trial.suggest_int(name, int(low), int(high), log=log)
    return trial.suggest_float(name, float(low), float(high), log=log)


def _feasible(algo: str, values: dict, base: dict) -> dict:
    """PPO's minibatch cannot exceed the rollout: batch_size is capped at n_steps x
    num_envs (as the RL Zoo does), so no sampled point is lost to it."""
    if algo == "ppo" and "batch_size" in values:
        rollout = values.get("n_steps", base.get("n_steps", 128)) * values.get(
            "num_envs", base.get("num_envs", 8))
        values = {**values, "batch_size": min(values["batch_size"], rollout)}
    return values


# ------------------------------------------------------------------ samplers and pruners
def make_sampler(name: str, seed: int):
    import optuna

    if name == "tpe":
        return optuna.samplers.TPESampler(seed=seed, constant_liar=True)
    if name == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    if name == "qmc":
        return optuna.samplers.QMCSampler(seed=seed)
    if name == "gp":
        return optuna.samplers.GPSampler(seed=seed)
    if name == "cmaes":
        try:
            import cmaes  # noqa: F401
        except ImportError:
            raise ValueError("--sampler cmaes needs the cmaes package: pip install "
                             "cmaes") from None
        return optuna.samplers.CmaEsSampler(seed=seed)
    raise ValueError(f"--sampler {name!r}: choose one of {', '.join(SAMPLERS)}")


def make_pruner(name: str, evaluations: int):
    """``evaluations``: the periodic evaluations of a run (the pruner's steps)."""
    import optuna

    if name == "median":  # as the RL Zoo: 5 trials before it prunes, a third of a run first
        return optuna.pruners.MedianPruner(n_startup_trials=5,
                                           n_warmup_steps=evaluations // 3)
    if name == "halving":
        return optuna.pruners.SuccessiveHalvingPruner()
    if name == "none":
        return optuna.pruners.NopPruner()
    raise ValueError(f"--pruner {name!r}: choose one of {', '.join(PRUNERS)}")


_STORAGES: dict[str, Any] = {}  # one per process and file: opening one checks the schema


def _storage(url: str):
    """The study's SQLite file, opened once per process. A long busy timeout: the workers
    and the driver write to one file. Where the file is in WAL mode (a local tune's, set by
    the driver: ``journal``), a commit does not wait for the disk (synchronous=NORMAL): a
    killed process loses nothing, a power cut at most the last commits, never the file."""
    import optuna
    from sqlalchemy import event

    if url not in _STORAGES:
        storage = optuna.storages.RDBStorage(url, engine_kwargs={"connect_args": {"timeout": 60}})

        @event.listens_for(storage.engine, "connect")
        def _sync(conn, record) -> None:
            if conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal":
                conn.execute("PRAGMA synchronous=NORMAL")

        storage.engine.dispose()  # the connection that checked the schema: without it
        _STORAGES[url] = storage
    return _STORAGES[url]


def journal(url: str, wal: bool) -> None:
    """The study file's journal: WAL (commits without a wait for the disk; every process on
    one machine) or SQLite's default rollback journal (also on a file system shared by
    several machines, where WAL is unsafe: a Ray cluster's)."""
    import sqlite3

    conn = sqlite3.connect(url.removeprefix("sqlite:///"), timeout=60)
    try:
        conn.execute(f"PRAGMA journal_mode={'WAL' if wal else 'DELETE'}")
    finally:
        conn.close()


_STUDIES: dict[tuple, Any] = {}  # one per worker process and tune


def _study(db: str, pruner: str, evaluations: int):
    """The study as a worker sees it, loaded once per process: Optuna's cache of finished
    trials then lives as long as the worker, so the pruner's read of every trial fetches only
    the trials that are new or were running (a study loaded per trial reads them all)."""
    import optuna

    key = (db, pruner, evaluations)
    if key not in _STUDIES:
        _quiet_optuna()
        _STUDIES[key] = optuna.load_study(study_name=STUDY_NAME, storage=_storage(_url(db)),
                                          pruner=make_pruner(pruner, evaluations))
    return _STUDIES[key]


def _quiet_optuna() -> None:
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)


@dataclass
class Reporter:
    """``Trainer.on_eval`` of a trial's run, in its worker: each evaluation goes to the
    study (the first seed's: ``watch``), and the run stops (``optuna.TrialPruned``) when the
    pruner says so or, for the other seeds, when the trial has been pruned already. The time
    it takes is the tuner's, recorded in the trial (``tuner_s_seedS``) when the run stops
    there or reaches its budget (every time without a ``budget``: one write less a call)."""

    db: str
    trial_id: int
    pruner: str
    evaluations: int
    eval_every: int
    seed: int
    watch: bool
    budget: int | None = None  # env steps: the tuner's time is stored at the last evaluation
    seconds: float = 0.0
    last_step: int = -1
    _trial: Any = field(default=None, repr=False)

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_trial": None}

    def __call__(self, env_steps: int, value: float) -> None:
        t0 = time.perf_counter()
        import optuna

        if not Path(self.db).is_file():  # a Ray node that does not see the driver's folder
            return
        if self._trial is None:
            self._trial = optuna.trial.Trial(_study(self.db, self.pruner, self.evaluations),
                                             self.trial_id)
        trial = self._trial
        storage = trial.study._storage
        # the scheduled evaluation just passed: the same step in every trial
        step = env_steps // self.eval_every
        if self.watch:
            prune = False
            if step > self.last_step and math.isfinite(value):
                trial.report(value, step)
                self.last_step = step
                prune = trial.should_prune()
        else:
            prune = storage.get_trial(self.trial_id).state.is_finished()
        last = prune or self.budget is None or env_steps >= self.budget
        self.seconds += time.perf_counter() - t0
        if last:
            try:
                storage.set_trial_user_attr(self.trial_id, f"tuner_s_seed{self.seed}",
                                            self.seconds)
            except RuntimeError:  # the driver has just told the trial (pruned): finished
                pass
        if prune:
            raise optuna.TrialPruned(f"pruned at env step {env_steps} (evaluation "
                                     f"{value:.4g})")


def _url(db: str | Path) -> str:
    return f"sqlite:///{Path(db).resolve()}"


# ------------------------------------------------------------------ the tuner
def objective(run_dir: str | Path, last: int) -> float:
    """The mean of the last ``last`` evaluations of a run (NaN if it has none)."""
    evals = [r["eval_mean"] for r in read_progress(run_dir, "eval")]
    evals = [v for v in evals if isinstance(v, int | float)]
    return float(sum(evals[-last:]) / len(evals[-last:])) if evals else float("nan")


class Tuner:
    """The study, and the trials' jobs as the sweep's loop asks for them (a JobSource)."""

    def __init__(self, s: TuneSettings):
        import optuna

        _quiet_optuna()
        self.s = s
        self.cls: type[TrainSettings] = settings_class(s.algo)
        self.out = Path(s.out or f"tunes/{s.algo}-{s.env}")
        if self.out.exists() and not self.out.is_dir():
            raise ValueError(f"--out {self.out} is a file, not a folder")
        self.space = load_space(s.algo, s.space)
        self.common, self.base = self._fixed()
        self.budget_key = "episodes" if self.cls.budget_unit == "episodes" else (
            "total_timesteps")
        self.budget = int(self.base[self.budget_key])
        self.eval_every = int(self.base["eval_every"])
        self.evaluations = self._evaluations()
        make_pruner(s.pruner, self.evaluations)  # a bad name fails here, before anything runs
        self.out.mkdir(parents=True, exist_ok=True)
        self.db = self.out / "study.db"
        journal(_url(self.db), wal=s.backend == "local")
        self.storage = _storage(_url(self.db))
        self.study = optuna.create_study(study_name=STUDY_NAME, storage=self.storage,
                                         direction="maximize", load_if_exists=True)
        self._check_same_tune()
        self.recovered = self._recover()
        done = len(self.study.get_trials(deepcopy=False))
        self.study.sampler = make_sampler(s.sampler, s.seed + done)  # no replayed samples
        self.pending: dict[int, dict] = {}  # trial number -> its trial, jobs and results
        self.tuner_s = 0.0
        self.started = time.perf_counter()
        self._finished: int | None = None
        self._tables_at = -math.inf  # when trials.csv and best.json were last written

    def _fixed(self) -> tuple[dict, dict]:
        """The ``--set`` values, and every run's settings besides the searched ones: the
        preset, then those, then the tune's budget and evaluation schedule."""
        s, cls = self.s, self.cls
        bad = sorted(set(s.set) & set(RESERVED + ("env", "preset")))
        if bad:
            raise ValueError(f"--set {bad[0]}: set by the tuner for every run")
        # a --set value fixes that parameter: it leaves the search space
        self.space = {k: v for k, v in self.space.items() if k not in s.set}
        if not self.space:
            raise ValueError("--set fixes every parameter of the search space: nothing left "
                             "to tune")
        validate(cls, s.set, "--set", cross=False)
        preset = load_preset(cls, s.env, s.preset)
        base = {**{f.name: getattr(cls(), f.name) for f in dataclasses.fields(cls)},
                **preset, **s.set, "env": s.env}
        key = "episodes" if cls.budget_unit == "episodes" else "total_timesteps"
        if s.budget is not None:
            base[key] = s.budget
        if s.eval_every is not None:
            base["eval_every"] = s.eval_every
        elif cls.budget_unit == "env_steps":
            base["eval_every"] = max(1, int(base[key]) // 10)
        if s.eval_episodes is not None:
            base["eval_episodes"] = s.eval_episodes
        fixed = {k: v for k, v in {**preset, **s.set}.items() if k != "env"}
        fixed |= {key: base[key], "eval_every": base["eval_every"],
                  "eval_episodes": base["eval_episodes"]}
        return fixed, base

    def _evaluations(self) -> int:
        """The periodic evaluations of a run; a budget with fewer than ``last`` (and than
        one) is refused."""
        s = self.s
        if self.eval_every < 1:
            raise ValueError("--eval-every must be >= 1: the tuner reads the periodic "
                             "evaluations")
        if self.cls.budget_unit == "episodes":  # episodes of unknown length: count on one
            return max(1, s.last)
        n = self.budget // self.eval_every
        if n < max(1, s.last):
            raise ValueError(
                f"--budget {self.budget} is too small for {max(1, s.last)} evaluation(s) "
                f"every {self.eval_every} env steps (--eval-every; the objective is the mean "
                f"of the last {s.last}, --last): give --budget >= "
                f"{max(1, s.last) * self.eval_every} or a smaller --eval-every")
        return n

    def _identity(self) -> dict:
        """What makes two tunes the same study (the sampler, pruner, workers and number of
        trials may change between runs of it)."""
        s = self.s
        return json.loads(json.dumps({"algo": s.algo, "env": s.env, "seeds": s.seeds,
                                      "last": s.last, "space": self.space,
                                      "fixed": self.common}))

    def _check_same_tune(self) -> None:
        mine = self._identity()
        theirs = self.study.user_attrs.get("tune")
        if theirs is None:
            self.study.set_user_attr("tune", mine)
            return
        differ = sorted(k for k in mine if mine[k] != theirs.get(k))
        if differ:
            raise ValueError(f"{self.out} holds a tune with other settings ({', '.join(differ)});"
                             " use another --out folder, or delete it to start over")

    def _recover(self) -> int:
        """Trials left running by a tune that was killed: failed (``interrupted``), their
        parameters queued again. How many."""
        import optuna

        n = 0
        for t in self.study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.RUNNING,)):
            self._interrupted(t._trial_id, t.number, t.params)
            n += 1
        return n

    def _interrupted(self, trial_id: int, number: int, params: dict) -> None:
        import optuna

        self.storage.set_trial_user_attr(trial_id, "interrupted", True)
        self.storage.set_trial_state_values(trial_id, optuna.trial.TrialState.FAIL)
        self.study.enqueue_trial(params, user_attrs={"rerun_of": number})

    def finished(self) -> int:
        """Trials that count towards ``trials``: complete, pruned, or failed on their own
        (counted once from the study, then as they are told)."""
        if self._finished is None:
            self._finished = self._count_finished()
        return self._finished

    def _count_finished(self) -> int:
        import optuna

        states = optuna.trial.TrialState
        return sum(t.state in (states.COMPLETE, states.PRUNED)
                   or (t.state == states.FAIL and not t.user_attrs.get("interrupted"))
                   for t in self.study.get_trials(deepcopy=False))

    # ---- the JobSource
    def more(self) -> list[Job]:
        t0 = time.perf_counter()
        try:
            running = sum(not e["told"] for e in self.pending.values())
            if self.finished() + running >= self.s.trials or (
                    self.s.timeout is not None
                    and time.perf_counter() - self.started > self.s.timeout):
                return []
            return self._ask()
        finally:
            self.tuner_s += time.perf_counter() - t0

    def _ask(self) -> list[Job]:
        trial = self.study.ask()
        values = _feasible(self.s.algo, {k: _suggest(trial, k, spec)
                                         for k, spec in self.space.items()}, self.base)
        trial.set_user_attr("settings", json.loads(json.dumps(values)))
        settings = {"env": self.s.env, **self.common, **values}
        label = f"trial{trial.number:04d}"
        jobs = [Job(self.s.algo, settings, label, seed,
                    str(self.out / label / f"seed{seed}"),
                    Reporter(str(self.db.resolve()), trial._trial_id, self.s.pruner,
                             self.evaluations, self.eval_every, seed, watch=seed == 0,
                             budget=self.budget if self.cls.budget_unit == "env_steps"
                             else None))
                for seed in range(self.s.seeds)]
        self.pending[trial.number] = {"trial": trial, "jobs": len(jobs), "results": {},
                                      "told": False}
        return jobs

    def done(self, job: Job, result: dict) -> None:
        t0 = time.perf_counter()
        try:
            number = int(job.label.removeprefix("trial"))
            entry = self.pending[number]
            entry["results"][job.seed] = result
            if not entry["told"] and str(result.get("error", "")).startswith("TrialPruned"):
                # at once: the trial's other seeds see it at their next evaluation and stop
                self._tell(entry["trial"], {job.seed: result})
                entry["told"] = True
                self._tables()
            if len(entry["results"]) == entry["jobs"]:
                del self.pending[number]
                if not entry["told"]:
                    self._tell(entry["trial"], entry["results"])
                    self._tables()
        finally:
            self.tuner_s += time.perf_counter() - t0

    def _tell(self, trial, results: dict[int, dict]) -> None:
        """Tell the study how ``trial`` ended (an interrupted one is queued again)."""
        import optuna

        interrupted = any(status_of(r) == "interrupted" for r in results.values())
        if self._finished is not None and not interrupted:
            self._finished += 1
        states = optuna.trial.TrialState
        statuses = {seed: status_of(r) for seed, r in results.items()}
        errors = {seed: str(r.get("error", "")) for seed, r in results.items()}
        train_s = sum(_train_s(r) for r in results.values())
        trial.set_user_attr("train_wall_s", round(train_s, 4))
        if interrupted:
            self._interrupted(trial._trial_id, trial.number, trial.params)
            return
        pruned = [seed for seed, e in errors.items() if e.startswith("TrialPruned")]
        if pruned:
            self.study.tell(trial, state=states.PRUNED)
            return
        bad = [seed for seed, v in statuses.items() if v != "ok"]
        if bad:
            seed = bad[0]
            why = errors[seed] or f"the run {statuses[seed]} (a non-finite loss or parameter)"
            trial.set_user_attr("error", f"seed {seed}: {why}")
            self.study.tell(trial, state=states.FAIL)
            return
        values = [objective(results[seed]["run_dir"], self.s.last) for seed in sorted(results)]
        if not all(math.isfinite(v) for v in values):
            trial.set_user_attr("error", "no finite evaluation")
            self.study.tell(trial, state=states.FAIL)
            return
        trial.set_user_attr("objective_by_seed", values)
        self.study.tell(trial, sum(values) / len(values))

    # ---- the outputs
    def best(self):
        import optuna

        done = self.study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))
        return max(done, key=lambda t: t.value) if done else None

    def best_preset(self) -> dict | None:
        """The preset of the best trial: everything its runs were trained with but the env,
        the seed and where the runs lived."""
        best = self.best()
        if best is None:
            return None
        preset = {**self.common, **best.user_attrs["settings"]}
        validate(self.cls, {**preset, "env": self.s.env}, "best.json")  # trainable as is
        return preset

    def _tables(self) -> None:
        """After a trial: the tables, at most every ``TABLES_EVERY_S`` (and at the end)."""
        if time.perf_counter() - self._tables_at > TABLES_EVERY_S:
            self.write_tables()

    def write_tables(self) -> None:
        """trials.csv and best.json (the study itself is in study.db all along)."""
        self._tables_at = time.perf_counter()
        import csv
        import io

        trials = self.study.get_trials(deepcopy=False)
        names = list(self.space)
        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow(["trial", "state", "objective", *names, "train_wall_s", "error"])
        for t in trials:
            settings = t.user_attrs.get("settings", {})
            w.writerow([t.number, _state(t), "" if t.value is None else f"{t.value:.6g}",
                        *[_cell(settings.get(n, t.params.get(n))) for n in names],
                        t.user_attrs.get("train_wall_s", ""), t.user_attrs.get("error", "")])
        atomic_write(self.out / "trials.csv", buf.getvalue())
        preset = self.best_preset()
        if preset is not None:
            write_json(self.out / "best.json", preset)

    def importances(self) -> dict[str, float]:
        import optuna

        try:
            with warnings.catch_warnings():  # "too few trials": an empty answer says it
                warnings.simplefilter("ignore")
                if len(self.study.get_trials(states=(optuna.trial.TrialState.COMPLETE,))) < 2:
                    return {}
                return {k: float(v) for k, v in
                        optuna.importance.get_param_importances(self.study).items()}
        except (ValueError, RuntimeError, ZeroDivisionError):  # too few complete trials
            return {}

    def summary(self, wall_s: float) -> dict:
        trials = self.study.get_trials(deepcopy=False)
        train_s = sum(float(t.user_attrs.get("train_wall_s", 0.0) or 0.0) for t in trials)
        reporter_s = sum(float(v) for t in trials for k, v in t.user_attrs.items()
                         if k.startswith("tuner_s_seed"))
        best = self.best()
        counts: dict[str, int] = {}
        for t in trials:
            counts[_state(t)] = counts.get(_state(t), 0) + 1
        return {"algo": self.s.algo, "env": self.s.env, "out": str(self.out),
                "trials": len(trials), "states": counts, "recovered": self.recovered,
                "best_trial": None if best is None else best.number,
                "best_value": None if best is None else best.value,
                "best_settings": self.best_preset(), "importances": self.importances(),
                "wall_s": round(wall_s, 3), "trials_train_wall_s": round(train_s, 3),
                "tuner_driver_s": round(self.tuner_s, 4),
                "tuner_worker_s": round(reporter_s, 4),
                "tuner_overhead": ((self.tuner_s + reporter_s) / train_s) if train_s else None}


def _cell(value) -> str:
    return "" if value is None else json.dumps(value)


def _train_s(result: dict) -> float:
    """A run's training time; a pruned one's from its summary.json (its result is the
    exception's)."""
    if "train_wall_s" not in result:
        try:
            result = json.loads((Path(result["run_dir"]) / "summary.json").read_text())
        except (KeyError, OSError, ValueError):
            return 0.0
    return float(result.get("train_wall_s") or 0.0)


def _state(t) -> str:
    if t.state.name == "FAIL" and t.user_attrs.get("interrupted"):
        return "interrupted"
    return t.state.name.lower()


def history_plot(study, path: Path, title: str) -> None:
    """The objective of every complete trial and the best so far, by trial number; a pruned
    trial at the last evaluation it reported."""
    import io

    from matplotlib.figure import Figure  # no pyplot: the caller's backend is left as it is

    trials = [t for t in study.get_trials(deepcopy=False) if t.value is not None]
    done = [t for t in trials if t.state.name == "COMPLETE"]
    pruned = [t for t in trials if t.state.name == "PRUNED"]
    if not trials:
        return
    fig = Figure(figsize=(6, 3.5))
    ax = fig.subplots()
    if pruned:
        ax.scatter([t.number for t in pruned], [t.value for t in pruned], s=10, marker="x",
                   color="0.6", label="pruned (its last evaluation)")
    if done:
        xs, ys = [t.number for t in done], [t.value for t in done]
        ax.scatter(xs, ys, s=14, color="C0", label="complete: objective")
        ax.step(xs, [max(ys[: i + 1]) for i in range(len(ys))], where="post", color="C1",
                label="best so far")
    ax.set_xlabel("trial")
    ax.set_ylabel("objective")
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    atomic_write(path, buf.getvalue())


def tune(s: TuneSettings, progress: bool = False) -> dict:
    """Run the study to ``s.trials`` finished trials (continuing the one in ``s.out``); the
    summary (also in ``out/tune.json``). Ctrl-C: the running trials save and are queued
    again, and KeyboardInterrupt is raised."""
    check(s, "tune settings")  # types and ranges, one line each
    try:
        import optuna  # noqa: F401
    except ImportError:
        raise ValueError("rlf tune needs Optuna: pip install 'rlfoundations[tune]'") from None
    if s.backend not in ("local", "ray"):
        raise ValueError(f"--backend must be 'local' or 'ray', got {s.backend!r}")
    if s.backend == "ray" and s.ray_address:
        check_ray_address(s.ray_address)  # before the study: Ray would wait for minutes
    make_sampler(s.sampler, s.seed)  # a bad name: before anything is written
    t0 = time.perf_counter()
    tuner = Tuner(s)
    try:
        run_jobs([], tuner.out, s.workers, s.backend, progress=progress,
                 ray_address=s.ray_address, source=tuner,
                 total=max(0, s.trials - tuner.finished()) * s.seeds)
    finally:
        tuner.write_tables()
    summary = tuner.summary(time.perf_counter() - t0)
    write_json(tuner.out / "importances.json", summary["importances"])
    history_plot(tuner.study, tuner.out / "history.png", f"{s.algo} on {s.env}")
    write_json(tuner.out / "tune.json", summary)
    return summary
