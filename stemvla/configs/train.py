"""Typed train / eval configuration for the recipes, with presets and ``key=value`` overrides.

A :class:`TrainConfig` groups :class:`DataConfig`, :class:`OptimConfig`, :class:`EvalConfig` and
:class:`LogConfig`. Presets: ``quick`` (a smoke run in minutes), ``default`` (the embedded
``python -m stemvla.recipes.offline_bc`` run: scripted LIBERO-Object demos, ``small`` on the CPU),
``spatial-suite`` / ``object-suite`` / ``goal-suite`` / ``long-suite`` (one policy for all 10 tasks
of a suite, evaluated on all 500 init states), ``suite-quick`` (a two-task smoke run of that path)
and ``paper`` (Table 1 of the paper: batch 20, 40 epochs, 6e-4 / 1.5e-4, GPU).

Overrides follow the torchrl-recipe / nanoGPT style: ``optim.lr=3e-4 data.num_demos=20
eval.num_episodes=10``; top-level fields need no prefix (``seed=1 resume=true``). ``model.<dotted>``
reaches any field of the model config (``model.backbone.num_layers=2``). Values are typed by the
fields (:mod:`stemvla.configs.cli`); a bad value or an unknown key raises a one-line
:class:`ConfigError`. Each field's attribute docstring is its ``--help`` text.

Example:
    >>> cfg = train_config("quick", **{"optim.lr": "1e-3", "eval.num_episodes": "2"})
    >>> cfg.optim.lr, cfg.eval.num_episodes, cfg.model
    (0.001, 2, 'tiny')
    >>> train_config("quick", **{"optim.lrr": 1.0})
    Traceback (most recent call last):
    ...
    stemvla.configs.cli.ConfigError: unknown config key 'optim.lrr'; the closest valid key is 'optim.lr' (--help lists them)
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

from stemvla.configs import cli
from stemvla.configs.cli import ConfigError

__all__ = [
    "PRESETS",
    "ConfigError",
    "DataConfig",
    "EvalConfig",
    "LogConfig",
    "OptimConfig",
    "TrainConfig",
    "apply_overrides",
    "check_eval_config",
    "check_train_config",
    "geometry_coeff",
    "model_overrides",
    "parse_overrides",
    "train_config",
    "valid_keys",
]

RenderMode = Literal["default", "fast", "lowpoly"]


@dataclass
class DataConfig:
    """Where the demonstrations come from and how they are windowed."""

    source: str = "generated"
    """``generated`` (scripted demos of ``suite``/``tasks``, made once into ``cache_dir``), a file or
    directory of LIBERO HDF5 files (the released datasets), ``lerobot:<root-or-repo>`` or ``synthetic``."""
    suite: str = "libero_object"
    """LIBERO suite of the generated demos (libero_object, libero_spatial, libero_goal, libero_10, libero_90)."""
    tasks: tuple[int, ...] = (0,)
    """Task ids of the generated demos, e.g. ``(0,1)``."""
    num_demos: int = 50
    """Generated demos per task."""
    cache_dir: str = "~/.cache/stemvla"
    """Generated demos, frame stores and feature caches live here."""
    val_fraction: float = 0.1
    """Fraction of the episodes held out for the validation loss."""
    cache_features: bool = True
    """Precompute the frozen VGGT features once (false: recompute them every step)."""
    feature_dtype: Literal["float32", "bfloat16", "float16"] = "bfloat16"
    """Storage dtype of the feature cache."""
    action_norm: Literal["min_max", "quantile", "mean_std"] = "min_max"
    """Normalisation of the arm actions (the gripper stays +-1)."""
    image_shift: int = 0
    """Training-time random shift of the camera images, in pixels (0: off)."""
    render_mode: RenderMode = "default"
    """Rendering of generated demos: LIBERO's ``default``, ``fast`` or ``lowpoly`` (docs/envs.md)."""
    action_noise: float = 0.0
    """Generated demos: DART noise std on the executed arm command (the labels stay clean)."""
    drop_height: float = 0.0
    """Generated demos: release this high (m) above the basket's rim (0: at its floor; docs/expert.md)."""
    lerobot_key_map: str = ""
    """``lerobot:`` sources: ``column=key,...`` changes to ``stemvla.data.lerobot.LEROBOT_KEY_MAP`` (keys ``/``-nested)."""


@dataclass
class OptimConfig:
    """AdamW with two parameter groups (backbone + trainable encoders, action head), cosine + warm-up."""

    lr: float = 6e-4
    """Learning rate of the backbone, the encoders that train and the foresight heads."""
    head_lr: float = 1.5e-4
    """Learning rate of the action head (DiT / flow)."""
    weight_decay: float = 1e-4
    """AdamW weight decay."""
    betas: tuple[float, float] = (0.9, 0.95)
    """AdamW betas."""
    warmup_fraction: float = 0.05
    """Fraction of the steps spent in linear warm-up."""
    min_lr_fraction: float = 0.1
    """The cosine schedule ends at this fraction of each learning rate."""
    grad_clip: float = 1.0
    """Gradient-norm clip."""
    batch_size: int = 20
    """Samples per optimizer step, per process under DDP."""
    epochs: float = 40.0
    """Passes over the training frames; ``max_steps`` wins when > 0."""
    max_steps: int = 0
    """Optimizer steps (0: from ``epochs``)."""
    action_coeff: float = 1.0
    """Weight of the action loss."""
    geometry_coeff: float | None = None
    """Weight of the FSGWP loss; none: the actor's own (GEOMETRY_COEFF: dit 0.1, flow 0.3)."""
    image_coeff: float = 0.1
    """Weight of the future-pixel loss."""
    noise_draws: int = 1
    """Noise draws per sample in the action loss, averaged (DreamVLA: 8)."""
    flow_time: Literal["uniform", "beta"] = "uniform"
    """The flow actor's training time distribution (beta: pi0's)."""
    ema_decay: float = 0.0
    """> 0: checkpoints and evaluation use an EMA of the weights (stemvla.training.ema)."""


@dataclass
class EvalConfig:
    """The LIBERO evaluation protocol (also used by ``python -m stemvla.recipes.evaluate``)."""

    suite: str = "libero_object"
    """LIBERO suite to evaluate on."""
    tasks: tuple[int, ...] = (0,)
    """Task ids to evaluate, e.g. ``(0,1)``."""
    num_episodes: int = 50
    """Init states per task, in "cycle" order from ``init_state_offset``."""
    init_state_offset: int = 0
    """First init state of each task."""
    max_steps: int = 0
    """Episode step limit (0: the suite's standard limit, SUITE_MAX_STEPS)."""
    settle_steps: int = 10
    """No-op steps before the policy acts."""
    render_mode: RenderMode = "default"
    """Rendering: the demos' mode (``fast`` / ``lowpoly`` for such demos; docs/envs.md)."""
    hard_reset: bool = False
    """Rebuild the MuJoCo model at every reset (LIBERO's default; ~5 s each)."""
    replan_every: int = 4
    """Env steps executed from each predicted chunk before replanning."""
    num_envs: int = 1
    """Parallel envs (torchrl ParallelEnv) per task."""
    seed: int = 0
    """Base of the per-episode seeds."""
    num_videos: int = 3
    """Episodes per task saved as MP4."""
    video_fps: int = 20
    """Frame rate of the videos."""
    video_size: int = 256
    """Pixels per camera in the videos (rendered apart from the policy's ``camera_size``)."""
    device: str = "auto"
    """Device of the policy: ``auto`` (the device it was trained on if this machine has it, else cpu), ``cpu``, ``cuda``, ``cuda:k``."""
    amp: bool = False
    """bf16 autocast for inference (slower than fp32 for small models on these CPUs)."""
    still_history: bool = False
    """Diagnostic: the policy sees every history frame as the current one."""
    instruction: Literal["own", "swapped", "blank"] = "own"
    """``own``: each task's instruction; ``swapped``: task k's goal and instruction in the scene (init
    states) of the next evaluated task; ``blank``: an empty instruction (the control for swapped)."""
    perturbation: Literal["", "swap", "lan", "object", "task"] = ""
    """LIBERO-PRO perturbation: swap (positions), lan (paraphrase), object or task; empty: none."""


@dataclass
class LogConfig:
    """Where the training metrics go."""

    backend: Literal["csv", "wandb"] = "csv"
    """``csv`` (default) or ``wandb`` (plus a CSV copy)."""
    wandb_project: str = "stemvla"
    """wandb project name."""
    wandb_mode: Literal["auto", "online", "offline", "disabled"] = "auto"
    """``auto``: ``$WANDB_MODE`` when set, else online if the user is logged in (WANDB_API_KEY / netrc),
    else offline; ``disabled``: the CSV logger only."""
    log_every: int = 10
    """Steps between logged training metrics."""
    progress: bool = True
    """Show a tqdm progress bar."""


@dataclass
class TrainConfig:
    """Everything ``python -m stemvla.recipes.offline_bc`` needs."""

    preset: str = "default"
    """The preset this config started from (the first word of the command line)."""
    model: Literal["tiny", "small", "paper"] = "small"
    """Model preset (stemvla.policy.config); ``model.<field>`` keys change its fields."""
    actor: Literal["dit", "flow"] = "dit"
    """Action head: DiT (diffusion) or flow matching."""
    model_overrides: dict[str, Any] = field(default_factory=dict)
    """Model fields changed from the preset, filled from the ``model.<field>`` keys."""
    seed: int = 0
    """Seed of the weights, data order and noise."""
    device: str = "auto"
    """auto | cpu | cuda | cuda:1."""
    amp: bool = False
    """bf16 autocast; on these CPUs fp32 trains ``small`` faster (docs/results/training-throughput.md)."""
    threads: int = 0
    """Torch threads per process; 0: auto (1 when the cores are oversubscribed)."""
    compile: bool = False
    """torch.compile the blocks' tensor nets (StemVLAPolicy.compile_nets)."""
    out_dir: str = "runs"
    """Runs are written to ``out_dir/run_name``."""
    run_name: str = ""
    """Run directory name (default: <preset>-<model>-<actor>-<time>)."""
    init_from: str = ""
    """Checkpoint (or run dir) to initialise the weights from (fine-tuning)."""
    resume: bool = False
    """Continue ``run_name``'s (or the newest run's) latest checkpoint with its saved config."""
    checkpoint_every: int = 200
    """Steps between checkpoints; one is also written at the end."""
    val_every: int = 200
    """Steps between validation-loss passes (0: only at the end)."""
    val_batches: int = 8
    """Batches per validation-loss pass."""
    sim_eval_every: int = 0
    """Steps between periodic simulator evaluations (0: only at the end)."""
    sim_eval_episodes: int = 5
    """Held-out init states of the periodic evaluation."""
    select_by: Literal["success", "val_loss", "last"] = "success"
    """Which checkpoint BEST links."""
    final_eval: bool = True
    """Evaluate in LIBERO after training (the ``eval`` protocol)."""
    data: DataConfig = field(default_factory=DataConfig)
    """Demonstrations."""
    optim: OptimConfig = field(default_factory=OptimConfig)
    """Optimizer and losses."""
    eval: EvalConfig = field(default_factory=EvalConfig)
    """Evaluation protocol."""
    log: LogConfig = field(default_factory=LogConfig)
    """Logging."""

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        """Inverse of :meth:`to_dict` (reads a checkpoint's ``config.json["train"]``).

        Example:
            >>> cfg = train_config("quick", **{"model.camera_size": "32"})
            >>> TrainConfig.from_dict(cfg.to_dict()) == cfg
            True
        """
        return cli.restore(cls(), data)


# ------------------------------------------------------------------------------------------ presets
def _quick() -> TrainConfig:
    """A smoke run in minutes: ``tiny``, 4 demos, 30 steps, a 2-episode evaluation."""
    cfg = TrainConfig(preset="quick", model="tiny")
    cfg.data.num_demos = 4
    cfg.data.render_mode = "lowpoly"
    cfg.eval.render_mode = "lowpoly"
    cfg.optim.max_steps = 30
    cfg.optim.batch_size = 8
    cfg.checkpoint_every = 15
    cfg.val_every = 15
    cfg.val_batches = 2
    cfg.eval.num_episodes = 2
    cfg.eval.max_steps = 40
    cfg.eval.num_videos = 1
    cfg.log.log_every = 5
    cfg.model_overrides = {"camera_size": 128}
    return cfg


def _default() -> TrainConfig:
    """The embedded CPU run: 50 scripted DART demos of LIBERO-Object task 0, ``small``, lowpoly rendering."""
    cfg = TrainConfig(preset="default")
    cfg.data.num_demos = 50
    cfg.data.render_mode = "lowpoly"  # demos and evaluation: far cheaper frames than LIBERO's (docs/envs.md)
    cfg.data.action_noise = 0.2  # DART: clean demos did not work (docs/results/default-run.md)
    cfg.data.image_shift = 6
    cfg.optim.batch_size = 32
    cfg.optim.epochs = 0.0
    cfg.optim.max_steps = 3000  # 2500 did less well (docs/results/default-run.md)
    cfg.checkpoint_every = 500
    cfg.val_every = 500
    cfg.select_by = "last"
    cfg.eval.num_envs = 2
    cfg.eval.render_mode = "lowpoly"
    cfg.eval.replan_every = 2  # the best of 8, 4, 2 on the same checkpoint (docs/results/default-run.md)
    return cfg


def _paper() -> TrainConfig:
    """Table 1 of the paper on GPUs: ``paper`` model, batch 20, 40 epochs, bf16 (LIBERO-90 data)."""
    cfg = TrainConfig(preset="paper", model="paper", amp=True, data=DataConfig(source="datasets/libero_90"))
    cfg.eval.amp = True
    cfg.optim.batch_size = 20
    cfg.optim.epochs = 40.0
    cfg.checkpoint_every = 2000
    cfg.val_every = 2000
    cfg.sim_eval_every = 10000
    cfg.sim_eval_episodes = 10
    return cfg


# One language-conditioned policy per suite (the paper's Table 2 protocol at CPU scale): scripted
# demos of every task, evaluated on every task's 50 init states (500 episodes).
SUITES = {"spatial": "libero_spatial", "object": "libero_object", "goal": "libero_goal", "long": "libero_10"}


def _suite_preset(name: str) -> TrainConfig:
    """One policy for all 10 tasks of the named suite: the default run's recipe, 8000 steps (long: 10000).

    Ten tasks share the training budget of one policy, so it trains longer than the one-task
    default; the instruction (each task's LIBERO language) is the only input that tells the ten
    LIBERO-Goal tasks apart.
    """
    cfg = _default()
    cfg.preset = f"{name}-suite"
    cfg.data.suite = cfg.eval.suite = SUITES[name]
    cfg.data.tasks = cfg.eval.tasks = tuple(range(10))
    cfg.optim.max_steps = 10000 if name == "long" else 8000
    cfg.checkpoint_every = cfg.val_every = 1000
    cfg.eval.num_videos = 1
    return cfg


def _suite_quick() -> TrainConfig:
    """A two-task LIBERO-Goal smoke run of the suite path (tiny, minutes)."""
    cfg = _quick()
    cfg.preset = "suite-quick"
    cfg.data.suite = cfg.eval.suite = "libero_goal"
    cfg.data.tasks = cfg.eval.tasks = (1, 7)
    cfg.eval.num_episodes = 1
    return cfg


PRESETS = {
    "quick": _quick,
    "default": _default,
    "paper": _paper,
    **{f"{name}-suite": functools.partial(_suite_preset, name) for name in SUITES},
    "suite-quick": _suite_quick,
}

# The FSGWP loss weight each actor gets unless ``optim.geometry_coeff`` is set: the paper's 0.1 for
# both. The flow actor's earlier 0.3 was chosen while an env bug made its evaluations seed-dependent;
# with the fixed env 0.1 gives 94% over three seeds (docs/results/flow-actor.md).
GEOMETRY_COEFF = {"dit": 0.1, "flow": 0.1}

# Model settings each actor gets unless ``model.<key>`` is set: the flow actor samples with 2 Euler
# steps, the setting of every measured flow run (as successful as 10 and faster, docs/results/flow-actor.md).
ACTOR_MODEL_DEFAULTS: dict[str, dict[str, Any]] = {"flow": {"actor.num_inference_steps": 2}}


def model_overrides(cfg: TrainConfig) -> dict[str, Any]:
    """The ``make_stemvla`` overrides of a run: the actor's defaults, then ``model.<key>`` entries.

    Example:
        >>> model_overrides(train_config("quick", actor="flow"))["actor.num_inference_steps"]
        2
        >>> model_overrides(train_config("quick", actor="flow", **{"model.actor.num_inference_steps": "5"}))[
        ...     "actor.num_inference_steps"]
        5
    """
    return {**ACTOR_MODEL_DEFAULTS.get(cfg.actor, {}), **cfg.model_overrides}


def geometry_coeff(cfg: TrainConfig) -> float:
    """The FSGWP loss weight of a run: ``optim.geometry_coeff`` when set, else the actor's own.

    Example:
        >>> geometry_coeff(train_config("default")), geometry_coeff(train_config("default", actor="flow"))
        (0.1, 0.1)
        >>> geometry_coeff(train_config("default", actor="flow", **{"optim.geometry_coeff": "0.3"}))
        0.3
    """
    if cfg.optim.geometry_coeff is not None:
        return cfg.optim.geometry_coeff
    if cfg.actor not in GEOMETRY_COEFF:
        raise ConfigError(
            f"actor={cfg.actor!r} has no default optim.geometry_coeff; choose one of "
            f"{sorted(GEOMETRY_COEFF)} or set optim.geometry_coeff"
        )
    return GEOMETRY_COEFF[cfg.actor]


# ------------------------------------------------------------------------------------------ overrides
def parse_overrides(argv: Sequence[str]) -> dict[str, Any]:
    """``["a.b=1", "--c", "x"]`` -> ``{"a.b": "1", "c": "x"}`` (values stay text; typed on apply).

    Example:
        >>> parse_overrides(["optim.lr=1e-3", "--seed=2"])
        {'optim.lr': '1e-3', 'seed': '2'}
    """
    return cli.parse_command_line(argv, TrainConfig()).overrides


def train_config(preset: str = "default", **overrides: Any) -> TrainConfig:
    """A preset with dotted overrides applied (text is parsed to the field's type).

    Example:
        >>> train_config("quick", seed="3", **{"model.backbone.num_layers": "2"}).model_overrides
        {'camera_size': 128, 'backbone.num_layers': 2}
    """
    if preset not in PRESETS:
        raise ConfigError(f"unknown train preset {preset!r}; choose one of {', '.join(PRESETS)}")
    return apply_overrides(PRESETS[preset](), overrides)


def apply_overrides(cfg: TrainConfig, overrides: dict[str, Any]) -> TrainConfig:
    """A copy of ``cfg`` with dotted overrides applied; ``model.<dotted>`` keys are typed by the
    fields of the model preset (``model``, set first when the overrides change it).

    Example:
        >>> base = train_config("quick")
        >>> apply_overrides(base, {"seed": "3", "optim.lr": "1e-3"}).seed, base.seed
        (3, 0)
    """
    own = {k: v for k, v in overrides.items() if not k.startswith("model.")}
    cfg = cli.apply_overrides(cfg, own)
    model = {
        f"model_overrides.{k.removeprefix('model.')}": v
        for k, v in overrides.items()
        if k.startswith("model.")
    }
    return cli.apply_overrides(cfg, model, entries={"model_overrides": model_entries(cfg.model)})


def model_entries(preset: str) -> Any:
    """The typing of ``model.<dotted>`` keys: the fields of model preset ``preset``."""
    from stemvla.policy.config import SHORTCUTS, model_config

    return cli.typed_entries(model_config(preset), "model.", SHORTCUTS)


def model_keys(preset: str, overrides: dict[str, Any] | None = None) -> list[cli.Key]:
    """``model.<dotted>`` keys with the types and defaults of model preset ``preset`` with
    ``overrides`` (a train preset's ``model_overrides``), for ``--help``."""
    from stemvla.policy.config import model_config

    return cli.config_keys(model_config(preset, **(overrides or {})), "model.")


def valid_keys(cfg: Any, prefix: str = "") -> list[str]:
    """Every settable dotted key of a config dataclass.

    Example:
        >>> "optim.lr" in valid_keys(TrainConfig())
        True
    """
    return [k.name for k in cli.config_keys(cfg, prefix) if k.name != prefix + "model_overrides"]


# ------------------------------------------------------------------------------------------ value ranges
def _int_at_least(low: int) -> tuple[Any, str]:
    return (lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= low), f"an integer >= {low}"


def _number(low: float, high: float | None = None, *, open_low: bool = False, open_high: bool = False):
    def ok(v: Any) -> bool:
        if isinstance(v, bool) or not isinstance(v, int | float) or v != v:  # NaN
            return False
        above = v > low if open_low else v >= low
        below = high is None or (v < high if open_high else v <= high)
        return above and below

    lo, hi = ("(" if open_low else "["), (")" if open_high else "]")
    return ok, f"a number in {lo}{low:g}, {'inf' if high is None else f'{high:g}'}{hi}"


def _one_of(*choices: str) -> tuple[Any, str]:
    return (lambda v: v in choices), f"one of {choices}"


# key -> (test, what was expected); the keys a run cannot start with. Values that the blocks check
# themselves (model.*, optim.noise_draws, render modes) are left to them.
_TRAIN_RANGES: dict[str, tuple[Any, str]] = {
    "seed": _int_at_least(0),
    "threads": _int_at_least(0),
    "checkpoint_every": _int_at_least(0),
    "val_every": _int_at_least(0),
    "val_batches": _int_at_least(1),
    "sim_eval_every": _int_at_least(0),
    "sim_eval_episodes": (lambda v: isinstance(v, int) and 1 <= v <= 50, "an integer in [1, 50]"),
    "select_by": _one_of("success", "val_loss", "last"),
    "actor": _one_of("dit", "flow"),
    "data.num_demos": _int_at_least(1),
    "data.val_fraction": _number(0.0, 1.0, open_high=True),
    "data.image_shift": _int_at_least(0),
    "data.action_norm": _one_of("min_max", "quantile", "mean_std"),
    "data.feature_dtype": _one_of("float32", "bfloat16", "float16"),
    "data.action_noise": _number(0.0, 1.0),
    "data.drop_height": _number(0.0),
    "optim.lr": _number(0.0, open_low=True),
    "optim.head_lr": _number(0.0, open_low=True),
    "optim.weight_decay": _number(0.0),
    "optim.warmup_fraction": _number(0.0, 1.0),
    "optim.min_lr_fraction": _number(0.0, 1.0),
    "optim.grad_clip": _number(0.0, open_low=True),
    "optim.batch_size": _int_at_least(1),
    "optim.epochs": _number(0.0),
    "optim.max_steps": _int_at_least(0),
    "optim.ema_decay": _number(0.0, 1.0, open_high=True),
    "log.log_every": _int_at_least(1),
}
_EVAL_RANGES: dict[str, tuple[Any, str]] = {
    "num_episodes": (
        lambda v: isinstance(v, int) and 1 <= v <= 50,
        "an integer in [1, 50] (init states per task)",
    ),
    "init_state_offset": (lambda v: isinstance(v, int) and 0 <= v < 50, "an integer in [0, 49]"),
    "max_steps": _int_at_least(0),
    "settle_steps": _int_at_least(0),
    "replan_every": _int_at_least(1),
    "num_envs": _int_at_least(1),
    "seed": _int_at_least(0),
    "num_videos": _int_at_least(0),
    "video_fps": _int_at_least(1),
    "video_size": (lambda v: isinstance(v, int) and v >= 16 and v % 2 == 0, "an even integer >= 16"),
}


def check_values(cfg: Any, ranges: dict[str, tuple[Any, str]], prefix: str = "") -> None:
    """One-line :class:`ConfigError` for the first value of ``cfg`` outside its range.

    Example:
        >>> check_eval_config(EvalConfig(num_envs=0))
        Traceback (most recent call last):
        ...
        stemvla.configs.cli.ConfigError: config key 'eval.num_envs': expected an integer >= 1, got 0
    """
    for key, (ok, expected) in ranges.items():
        value: Any = cfg
        for part in key.split("."):
            value = getattr(value, part)
        if not ok(value):
            raise ConfigError(f"config key {prefix + key!r}: expected {expected}, got {value!r}")


def check_eval_config(cfg: EvalConfig, prefix: str = "eval.") -> EvalConfig:
    """Range checks of an :class:`EvalConfig` (the suite and task ids are checked against LIBERO by
    :func:`stemvla.evaluation.check_protocol`)."""
    check_values(cfg, _EVAL_RANGES, prefix)
    if not cfg.tasks or any(isinstance(t, bool) or not isinstance(t, int) or t < 0 for t in cfg.tasks):
        raise ConfigError(
            f"config key {prefix + 'tasks'!r}: expected task ids >= 0, got {tuple(cfg.tasks)!r}"
        )
    return cfg


def check_train_config(cfg: TrainConfig) -> TrainConfig:
    """Range checks of a whole :class:`TrainConfig`, its evaluation protocol included, so a bad value
    fails before training instead of in the final evaluation hours later.

    Example:
        >>> check_train_config(train_config("quick", **{"optim.batch_size": "-1"}))
        Traceback (most recent call last):
        ...
        stemvla.configs.cli.ConfigError: config key 'optim.batch_size': expected an integer >= 1, got -1
    """
    check_values(cfg, _TRAIN_RANGES)
    if not cfg.data.tasks or any(
        isinstance(t, bool) or not isinstance(t, int) or t < 0 for t in cfg.data.tasks
    ):
        raise ConfigError(f"config key 'data.tasks': expected task ids >= 0, got {tuple(cfg.data.tasks)!r}")
    check_eval_config(cfg.eval)
    return cfg
