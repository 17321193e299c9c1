"""Settings of every algorithm, checked in one way, and per-environment presets.

Torch-free on purpose: the CLI builds ``rlf train ALGO`` from these classes (tyro turns each
field and its docstring into an option and its ``--help``), and ``rlf mdp ...`` never pays
for importing torch.

    TrainSettings                 what every on-policy algorithm has: env, seed, policy, critic,
                                  optimizer, clipping, annealing, evaluation, run directory
    ReinforceSettings             budget in episodes, whole episodes per update
    ActorCriticSettings           budget in env steps, rollouts of n_steps x num_envs
      A2CSettings, PPOSettings

Validation. Each field's type carries its range (``Positive``, ``Unit``, ``Count``, ...:
``annotated_types`` constraints); pydantic's ``TypeAdapter`` checks a dict of values against
the dataclass in strict JSON mode (exact types, finite floats, ranges) and :func:`check`
turns its first error into one line that names the setting. Rules that tie two settings
together live in each class's ``cross_check``. Why pydantic and not a hand-written checker:
it already knows every type tyro parses (unions, literals, variadic tuples) and its strict
mode refuses what a typo produces (a string for a number, ``true`` for a count).

Presets (``rlfoundations/presets/<algo>.json``, in the spirit of the RL Zoo's yaml) hold
per-environment values, used by default; a user's preset file is checked the same way.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal, TypeVar

from annotated_types import Ge, Gt, Interval, Le, Lt, MinLen
from pydantic import AllowInfNan

# Range-carrying types: the one place a setting's valid values are written down.
Finite = Annotated[float, AllowInfNan(False)]
Positive = Annotated[float, Gt(0), AllowInfNan(False)]
NonNegative = Annotated[float, Ge(0), AllowInfNan(False)]
Unit = Annotated[float, Interval(ge=0, le=1)]  # gamma, lambda: [0, 1]
# Integers stop at what the code counts with: numpy's and torch's int64 (a budget, a size or a
# counter above 2**63 - 1 would overflow there, or be accepted and never reached).
MAX_COUNT = 2**63 - 1
Count = Annotated[int, Ge(1), Le(MAX_COUNT)]
NonNegativeInt = Annotated[int, Ge(0), Le(MAX_COUNT)]
# Envs stepped as one batch (training's num_envs, evaluation's episodes: one env each). Most
# envs are Python objects stepped one after another, each holding its own simulator: 4096 is
# what GPU-batched simulators (Isaac Gym) run, far beyond what a CPU steps usefully, and
# 100,000 of them take minutes to build before the first step.
MAX_ENVS = 4096
EnvCount = Annotated[int, Ge(1), Le(MAX_ENVS)]
# log std of a Gaussian policy: sigma = exp(log_std) stays a normal float32 (exp(89)
# overflows it, exp(-104) is 0); [-20, 2] is the range SAC clamps its log std to
# (Haarnoja et al.'s code, Stable-Baselines3): sigma from 2e-9 to 7.4.
LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0
LogStd = Annotated[float, Interval(ge=LOG_STD_MIN, le=LOG_STD_MAX), AllowInfNan(False)]
Seed = Annotated[int, Ge(0), Lt(2**31)]  # evaluation envs use seed + 10000
SeedCount = Annotated[int, Ge(1), Le(10_000)]  # seeds of a sweep: one run directory each
Layers = Annotated[tuple[Count, ...], MinLen(1)]

# Targets for envs whose Gymnasium spec has no reward_threshold.
DEFAULT_TARGETS = {"Pendulum-v1": -200.0}

S = TypeVar("S")


@dataclass
class TrainSettings:
    """Settings every algorithm has."""

    algo: ClassVar[str] = ""
    budget_unit: ClassVar[Literal["episodes", "env_steps"]] = "env_steps"

    env: str = "CartPole-v1"
    """Gymnasium environment id."""
    preset: str | None = None
    """Preset: an env id of the built-in presets, a JSON file of settings, or 'none'
    (default: the built-in preset for --env, if there is one)."""
    seed: Seed = 0
    """Seed of the networks, the action sampling and the envs (evaluation envs: seed + 10000)."""
    num_envs: EnvCount = 1
    """Environments stepped together as one batch (at most 4096)."""
    gamma: Unit = 0.99
    """Discount factor, in [0, 1]."""
    lr: Positive = 1e-3
    """Adam learning rate (> 0)."""
    adam_eps: Positive = 1e-8
    """Adam's epsilon (torch's default; Stable-Baselines3 and CleanRL use 1e-5 for PPO)."""
    max_grad_norm: Positive | None = None
    """Clip the gradient's global norm to this (None: no clipping)."""
    hidden: Layers | None = None
    """Hidden layer sizes of the policy (default: 64 64 for Discrete, 64 for Box)."""
    activation: Literal["relu", "tanh"] = "relu"
    """Hidden-layer activation (policy and value networks)."""
    normalize_obs: bool = False
    """Normalize observations by their running mean and variance (clipped to +-clip_obs),
    frozen at evaluation and saved with the model (Stable-Baselines3's VecNormalize)."""
    clip_obs: Positive = 10.0
    """Clip normalized observations to +-this."""
    eval_every: NonNegativeInt = 4096
    """Evaluate every this many env steps (0: only at the end)."""
    eval_episodes: EnvCount = 20
    """Episodes per evaluation, deterministic policy, on separate seeded envs (one env each,
    at most 4096)."""
    target: Finite | None = None
    """Evaluation mean that counts as solved (default: the env's reward_threshold)."""
    stop_when_solved: bool = False
    """Stop as soon as an evaluation reaches the target."""
    run_dir: str | None = None
    """Where to write the run (default: RUNS_ROOT/ALGO-ENV-sSEED-TIME)."""
    runs_root: str = "runs"
    """Parent folder of the default run directory."""
    save: bool = True
    """Write the run directory (config, progress, model, checkpoint, plot)."""
    overwrite: bool = False
    """Replace an existing run directory (default: refuse it; `rlf train --resume` continues
    one)."""
    checkpoint_every_s: NonNegative = 60.0
    """Write a checkpoint every this many seconds (0: only at the start and the end)."""
    checkpoint_every: NonNegativeInt = 0
    """Also write a checkpoint every this many updates (0: by time only)."""
    tensorboard: bool = False
    """Also log to RUN_DIR/tensorboard (needs the tensorboard extra)."""
    quiet: bool = False
    """No progress bar."""
    torch_threads: Count | Literal["auto"] = 1
    """torch intra-op threads for the updates. One is fastest for small networks. auto: one
    or two, whichever this run's own updates take less time with, checked again as it goes
    (rlfoundations.threads; two only where they give the same numbers bit for bit). The
    HalfCheetah-v5 preset takes auto, for its 256-256 networks. A sweep gives each job one
    unless its settings say otherwise."""
    lean_env: bool = True
    """Hopper-v5 and Walker2d-v5 step through rlfoundations.envs.lean (training and
    evaluation): the same MDP bit for bit as Gymnasium's, with less Python per step; off:
    Gymnasium's step."""

    @property
    def budget(self) -> int:
        """The budget, in ``budget_unit``."""
        raise NotImplementedError

    def cross_check(self) -> None:
        """Rules that tie settings together (ranges of single settings are in their types)."""


@dataclass
class OnPolicySettings(TrainSettings):
    """Settings of the on-policy path (``algos.base.OnPolicyAlgorithm``): the policy family,
    its critic V_phi, the loss's weights and the reward scaling."""

    anneal_lr: bool = False
    """Decay the learning rates linearly to 0 over the budget."""
    policy: Literal["auto", "categorical", "gaussian"] = "auto"
    """Policy family: auto picks Categorical for Discrete actions, Gaussian for Box."""
    log_std_init: LogStd = 0.0
    """Initial log standard deviation of a Gaussian policy, in [-20, 2]: sigma from 2e-9 to
    7.4, the range SAC clamps its log std to, where exp stays a float32 (exercise 3: 0)."""
    ortho_init: bool = False
    """Orthogonal initialization (gains sqrt 2 hidden, 0.01 policy head, 1 value head; biases
    0), as Stable-Baselines3 and CleanRL; off: PyTorch's default initialization."""
    vf_hidden: Layers = (64, 64)
    """Hidden sizes of the value network (the critic, or REINFORCE's value baseline)."""
    vf_lr: Positive | None = None
    """Learning rate of the value network (None: lr)."""
    vf_coef: NonNegative = 0.5
    """Weight of the value loss (mean squared error to the returns)."""
    ent_coef: NonNegative = 0.0
    """Weight of the entropy bonus."""
    reward_scale: Positive = 1.0
    """Multiply rewards by this for learning (values, advantages); logged returns stay raw."""
    normalize_reward: bool = False
    """Scale rewards for learning by the running std of the discounted return (VecNormalize,
    CleanRL's NormalizeReward; replaces reward_scale); logged returns stay raw."""
    clip_reward: Positive = 10.0
    """Clip scaled rewards to +-this."""


@dataclass
class ReinforceSettings(OnPolicySettings):
    """REINFORCE (lesson 71.5); defaults are the lesson's."""

    algo: ClassVar[str] = "reinforce"
    budget_unit: ClassVar[Literal["episodes", "env_steps"]] = "episodes"

    episodes: Count = 1000
    """Training episodes (the budget; rounded up to a multiple of episodes_per_update)."""
    episodes_per_update: Count = 1
    """Episodes in each gradient step (a multiple of num_envs)."""
    normalize_returns: bool = True
    """Normalize the returns of each update: (G - mean) / (std + 1e-8) (with a baseline,
    of G - b)."""
    loss_reduction: Literal["sum", "mean"] = "sum"
    """sum: sum over time, mean over episodes (the lesson's); mean: mean over all steps."""
    baseline: Literal["none", "mean", "value"] = "none"
    """Subtract nothing, the batch's mean return, or a learned V(s)."""
    vf_lr: Positive | None = 1e-3
    """Learning rate of the value baseline."""
    vf_coef: NonNegative = 1.0
    """Weight of the value baseline's loss."""

    @property
    def budget(self) -> int:
        return self.episodes

    def cross_check(self) -> None:
        if self.episodes_per_update % self.num_envs:
            raise ValueError(
                f"episodes_per_update ({self.episodes_per_update}) must be a positive "
                f"multiple of num_envs ({self.num_envs})")


@dataclass
class ActorCriticSettings(OnPolicySettings):
    """Settings of the algorithms that learn from fixed-length rollouts with a critic."""

    total_timesteps: Count = 100_000
    """Env steps to train for (the budget)."""
    n_steps: Count = 128
    """Steps per env in each rollout (a batch holds n_steps x num_envs transitions)."""
    gae_lambda: Unit = 0.95
    """GAE lambda: 1 is Monte Carlo minus V(s), 0 is the TD(0) residual."""
    max_grad_norm: Positive | None = 0.5
    normalize_advantage: bool = True
    """Normalize advantages, (A - mean) / (std + 1e-8): per minibatch in PPO, per batch in
    A2C."""
    shared_trunk: bool = False
    """Value head on the policy's hidden layers instead of its own network."""

    @property
    def budget(self) -> int:
        return self.total_timesteps


@dataclass
class A2CSettings(ActorCriticSettings):
    """A2C; defaults follow Stable-Baselines3's A2C (with Adam)."""

    algo: ClassVar[str] = "a2c"

    num_envs: EnvCount = 8
    n_steps: Count = 5
    lr: Positive = 7e-4
    gae_lambda: Unit = 1.0
    normalize_advantage: bool = False


@dataclass
class PPOSettings(ActorCriticSettings):
    """PPO; per-environment presets (rlfoundations/presets/ppo.json) are used by default."""

    algo: ClassVar[str] = "ppo"

    num_envs: EnvCount = 8
    batch_size: Count = 256
    """Minibatch size (at most n_steps x num_envs)."""
    n_epochs: Count = 10
    """Passes over each rollout."""
    clip_range: Positive = 0.2
    """eps of the clipped ratio."""
    anneal_clip: bool = False
    """Decay clip_range linearly to 0 over total_timesteps."""
    clip_range_vf: Positive | None = None
    """Clip V around V_old by this much in the value loss (None: no clipping)."""
    target_kl: Positive | None = None
    """Stop the epochs early when the approximate KL exceeds 1.5 x this (None: never)."""
    recompute_advantages: bool = False
    """Compute A_t and R_t again before every epoch but the first, with the critic as the
    last epoch left it (Andrychowicz et al. 2021, sec. 3.5); False: once per rollout."""
    fast_update: bool = True
    """Take the gradient steps with the hand-written backward pass
    (``rlfoundations.algos.ppo_fast``) where the networks allow it (a Gaussian MLP policy and
    a separate critic of the same hidden sizes); False: always the autograd reference."""

    def cross_check(self) -> None:
        rollout = self.n_steps * self.num_envs
        if self.batch_size > rollout:
            raise ValueError(f"batch_size ({self.batch_size}) must be at most the rollout, "
                             f"n_steps x num_envs = {rollout}")
        if self.batch_size < 2 and self.normalize_advantage:
            raise ValueError("batch_size must be >= 2 with normalize_advantage (one normalized "
                             "advantage is always 0, so nothing would be learned)")



@dataclass
class OffPolicySettings(TrainSettings):
    """Settings of the off-policy path (``algos.offpolicy.OffPolicyAlgorithm``): transitions
    go into a replay buffer, minibatches come out of it, target networks follow by Polyak
    averaging. Names and defaults as Stable-Baselines3's."""

    total_timesteps: Count = 100_000
    """Env steps to train for (the budget)."""
    buffer_size: Annotated[int, Ge(1), Le(2**31 - 1)] = 1_000_000
    """Transitions the replay buffer holds (a ring: the oldest go first)."""
    learning_starts: NonNegativeInt = 100
    """Env steps of uniformly random actions before learning starts."""
    batch_size: Count = 256
    """Transitions in each minibatch."""
    train_freq: Count = 1
    """Env steps (per env) between rounds of gradient steps."""
    gradient_steps: Count = 1
    """Gradient steps in each round."""
    tau: Annotated[float, Gt(0), Le(1)] = 0.005
    """Polyak coefficient: theta' <- tau theta + (1 - tau) theta' (1: a hard copy)."""
    target_update_interval: Count = 1
    """Gradient steps between target updates (DQN: env steps, as Stable-Baselines3)."""
    n_step: Annotated[int, Ge(1), Le(1000)] = 1
    """n-step returns: r_t + gamma r_t+1 + ... + gamma^(n-1) r_t+n-1 + gamma^n Q(s_t+n)."""
    hidden: Layers | None = None
    """Hidden layer sizes of the actor and every critic (default: the algorithm's)."""
    eval_every: NonNegativeInt = 10_000
    eval_episodes: EnvCount = 10
    checkpoint_every_s: NonNegative = 300.0
    """Write a checkpoint every this many seconds (0: only at the start and the end); a
    checkpoint holds the replay buffer (at 1M transitions, hundreds of MB)."""
    steps_per_batch: Count = 1000
    """Env steps between the trainer's log rows (one progress row of averaged metrics per
    this many steps; collection and gradient steps interleave inside)."""
    fast_update: bool = True
    """Take the gradient steps on the fast path (stacked critics, no critic gradients in
    the actor's loss); False: the plain autograd reference."""

    @property
    def budget(self) -> int:
        return self.total_timesteps

    def cross_check(self) -> None:
        if self.batch_size > self.buffer_size:
            raise ValueError(f"batch_size ({self.batch_size}) must be at most buffer_size "
                             f"({self.buffer_size})")


@dataclass
class DQNSettings(OffPolicySettings):
    """DQN (Mnih et al. 2015), Double DQN as a setting; defaults are Stable-Baselines3's."""

    algo: ClassVar[str] = "dqn"

    lr: Positive = 1e-4
    batch_size: Count = 32
    learning_starts: NonNegativeInt = 100
    train_freq: Count = 4
    tau: Annotated[float, Gt(0), Le(1)] = 1.0
    target_update_interval: Count = 10_000
    max_grad_norm: Positive | None = 10.0
    exploration_fraction: Unit = 0.1
    """Fraction of the budget over which epsilon falls linearly from its initial value."""
    exploration_initial_eps: Unit = 1.0
    """Epsilon of the epsilon-greedy behaviour policy at the start."""
    exploration_final_eps: Unit = 0.05
    """Epsilon after exploration_fraction of the budget."""
    double_q: bool = False
    """Double DQN: the online network picks argmax_a' Q(s', a'), the target network values it."""
    loss: Literal["huber", "mse"] = "huber"
    """Huber (smooth L1, as Stable-Baselines3) or squared TD error."""


@dataclass
class SACSettings(OffPolicySettings):
    """SAC (Haarnoja et al. 2018); defaults are Stable-Baselines3's."""

    algo: ClassVar[str] = "sac"

    lr: Positive = 3e-4
    ent_coef: Positive | Literal["auto"] = "auto"
    """alpha, the entropy temperature: a number, or auto (learned to target_entropy)."""
    ent_coef_init: Positive = 1.0
    """alpha at the start, with ent_coef auto."""
    target_entropy: Finite | Literal["auto"] = "auto"
    """The entropy alpha is tuned to (auto: -dim(A))."""


@dataclass
class TD3Settings(OffPolicySettings):
    """TD3 (Fujimoto et al. 2018); defaults are Stable-Baselines3's."""

    algo: ClassVar[str] = "td3"

    lr: Positive = 1e-3
    policy_delay: Count = 2
    """Critic updates per actor update (and per target update)."""
    target_policy_noise: NonNegative = 0.2
    """Std of the noise added to the target action (target policy smoothing)."""
    target_noise_clip: NonNegative = 0.5
    """Clip of that noise."""
    action_noise: NonNegative = 0.1
    """Std of the Gaussian exploration noise, in units of half the action range."""


ALGORITHM_SETTINGS: dict[str, type[TrainSettings]] = {
    cls.algo: cls for cls in (ReinforceSettings, A2CSettings, PPOSettings, DQNSettings,
                              SACSettings, TD3Settings)}


def settings_class(algo: str) -> type[TrainSettings]:
    if algo not in ALGORITHM_SETTINGS:
        raise ValueError(f"unknown algorithm {algo!r}; choose one of "
                         f"{', '.join(ALGORITHM_SETTINGS)}")
    return ALGORITHM_SETTINGS[algo]


# ------------------------------------------------------------------ validation
_ADAPTERS: dict[type, Any] = {}


def type_adapter(cls: type) -> Any:
    """pydantic's TypeAdapter of ``cls``, built once per class (building one is not free)."""
    if cls not in _ADAPTERS:
        from pydantic import TypeAdapter

        _ADAPTERS[cls] = TypeAdapter(cls)
    return _ADAPTERS[cls]


def validate(cls: type[S], values: dict[str, Any], where: str = "settings",
             cross: bool = True) -> S:
    """An instance of the dataclass ``cls`` from ``values``, every field checked.

    Unknown keys, wrong types (strictly: no "0.1" for a float, no true for an int) and
    values out of range raise ValueError or TypeError, one line naming the setting.
    ``cross``: also run the class's ``cross_check`` (off for partial values: a preset or
    overrides whose partners come later).
    """
    fields = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    values = {k.replace("-", "_"): v for k, v in values.items()}
    unknown = sorted(set(values) - fields)
    if unknown:
        raise ValueError(f"{where}: unknown setting {unknown[0]!r} for {cls.__name__}; "
                         f"valid: {', '.join(sorted(fields))}")
    from pydantic import ValidationError

    try:
        text = json.dumps(values)  # NaN and inf pass as NaN/Infinity, which pydantic refuses
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{where}: {exc}") from None
    try:
        obj = type_adapter(cls).validate_json(text, strict=True)
    except ValidationError as exc:
        raise _one_line(exc, where) from None
    if cross and hasattr(obj, "cross_check"):
        obj.cross_check()
    return obj


def _one_line(exc, where: str) -> Exception:
    """pydantic's first error as ``where: setting NAME: what (got VALUE)``."""
    err = exc.errors()[0]
    # a union's branch tags ("constrained-int", "literal['auto']") are not part of the name
    name = ".".join(str(p) for p in err["loc"]
                    if isinstance(p, int) or str(p).isidentifier()) or "?"
    msg = err["msg"][:1].lower() + err["msg"][1:]
    message = f"{where}: setting {name!r}: {msg} (got {err.get('input')!r})"
    wrong_type = err["type"].endswith("_type") or err["type"] == "none_required"
    return (TypeError if wrong_type else ValueError)(message)


def check(obj: S, where: str = "settings") -> S:
    """Validate a settings object (e.g. one tyro or the Python API built): every field's
    type and range, then ``cross_check``. Returns it unchanged, or raises one line."""
    validate(type(obj), dataclasses.asdict(obj), where)  # type: ignore[call-overload]
    return obj


# --------------------------------------------------------------------- presets
def builtin_presets(algo: str) -> dict[str, dict]:
    """The package's presets for ``algo``: {env id: {setting: value}}."""
    path = resources.files("rlfoundations") / "presets" / f"{algo}.json"
    if not path.is_file():
        return {}
    return json.loads(path.read_text())


def load_preset(cls: type[TrainSettings], env: str, preset: str | None) -> dict:
    """The preset values for (cls.algo, env): ``preset`` None picks the package's for
    ``env`` (none if it has none), "none" picks none, a name picks a built-in env entry, and
    a path reads a JSON object of settings. Each value is checked against ``cls``."""
    if preset == "none":
        return {}
    algo = cls.algo
    builtin = builtin_presets(algo)
    if preset is None:
        values, where = builtin.get(env, {}), f"built-in {algo} preset for {env}"
    elif preset in builtin:
        values, where = builtin[preset], f"built-in {algo} preset {preset}"
    else:
        path = Path(preset)
        if not path.is_file():
            raise FileNotFoundError(
                f"preset {preset!r} is neither a file nor a built-in {algo} preset "
                f"({', '.join(sorted(builtin)) or 'none'})")
        try:
            values = json.loads(path.read_bytes().decode("utf-8"))
        except UnicodeDecodeError as exc:
            raise ValueError(f"preset file {path}: not UTF-8 text (byte "
                             f"{exc.object[exc.start]:#04x} at offset {exc.start})") from None
        except json.JSONDecodeError as exc:
            raise ValueError(f"preset file {path}: not valid JSON ({exc})") from None
        except RecursionError:
            raise ValueError(f"preset file {path}: nested too deeply") from None
        if not isinstance(values, dict):
            raise ValueError(f"preset file {path}: expected a JSON object of settings")
        where = f"preset file {path}"
    validate(cls, values, where, cross=False)  # names, types and ranges, before anything runs
    return {k.replace("-", "_"): tuple(v) if isinstance(v, list) else v
            for k, v in values.items() if k != "preset"}


def make_settings(cls: type[TrainSettings], **overrides: Any) -> TrainSettings:
    """``cls`` filled from its defaults, then the preset for the env, then ``overrides``."""
    if overrides:
        validate(cls, overrides, "settings", cross=False)
    overrides = {k.replace("-", "_"): v for k, v in overrides.items()}
    env = overrides.get("env", cls.env)
    preset_values = load_preset(cls, env, overrides.get("preset"))
    return validate(cls, {**preset_values, **overrides}, "settings")
