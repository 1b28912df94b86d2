"""Typed train / eval configuration for the recipes, with presets and ``key=value`` overrides.

A :class:`TrainConfig` groups :class:`DataConfig`, :class:`OptimConfig`, :class:`EvalConfig` and
:class:`LogConfig`. Presets: ``quick`` (a smoke run in minutes), ``default`` (the embedded
``python -m stemvla.recipes.offline_bc`` run: scripted LIBERO-Object demos, ``small`` on the CPU),
``spatial-suite`` / ``object-suite`` / ``goal-suite`` / ``long-suite`` (one policy for all 10 tasks
of a suite, evaluated on all 500 init states), ``suite-quick`` (a two-task smoke run of that path)
and ``paper`` (Table 1 of the paper: batch 20, 40 epochs, 6e-4 / 1.5e-4, GPU).

Overrides follow the torchrl-recipe / nanoGPT style: ``optim.lr=3e-4 data.num_demos=20
eval.num_episodes=10``; top-level fields need no prefix (``seed=1 resume=true``). ``model.<dotted>``
reaches any field of the model config (``model.backbone.num_layers=2``). An unknown key raises a
:class:`ConfigError` whose one-line message lists the valid keys.

Example:
    >>> cfg = train_config("quick", **parse_overrides(["optim.lr=1e-3", "eval.num_episodes=2"]))
    >>> cfg.optim.lr, cfg.eval.num_episodes, cfg.model
    (0.001, 2, 'tiny')
    >>> train_config("quick", **{"optim.lrr": 1.0})
    Traceback (most recent call last):
    ...
    stemvla.configs.train.ConfigError: unknown config key 'optim.lrr'; valid keys in optim: ...
"""

from __future__ import annotations

import ast
import copy
import dataclasses
import functools
import types
import typing
from dataclasses import dataclass, field
from typing import Any

from stemvla._checks import StemVLAInputError


class ConfigError(StemVLAInputError):
    """A config key or value that does not exist or does not parse (one-line message)."""


@dataclass
class DataConfig:
    """Where the demonstrations come from and how they are windowed.

    ``source``: ``"generated"`` (scripted demos of ``suite``/``tasks``, made once into ``cache_dir``),
    a file or directory of LIBERO HDF5 files (the released datasets), or ``"lerobot:<root-or-repo>"``
    (a LeRobot v3 dataset directory, or torchrl's LeRobot cache; ``lerobot_key_map`` renames columns).
    """

    source: str = "generated"
    suite: str = "libero_object"
    tasks: tuple[int, ...] = (0,)
    num_demos: int = 50  # per task, for source="generated"
    cache_dir: str = "~/.cache/stemvla"  # generated demos, frame stores and feature caches
    val_fraction: float = 0.1
    cache_features: bool = True  # precompute the frozen VGGT features once (else recompute per step)
    feature_dtype: str = "bfloat16"  # storage dtype of the feature cache
    action_norm: str = "min_max"  # min_max | quantile | mean_std (the gripper stays +-1)
    image_shift: int = 0  # training-time random shift of the camera images, in pixels (0: off)
    render_mode: str = "default"  # generated demos: "default" (LIBERO's), "fast" or "lowpoly" (docs/envs.md)
    action_noise: float = 0.0  # generated demos: DART noise on the executed arm command (labels stay clean)
    # generated demos: release this high (m) above the basket's rim (0: at its floor; docs/expert.md)
    drop_height: float = 0.0
    # lerobot: sources: "column=key,..." changes to stemvla.data.lerobot.LEROBOT_KEY_MAP (key '/'-nested)
    lerobot_key_map: str = ""


@dataclass
class OptimConfig:
    """AdamW with two parameter groups (backbone + trainable encoders, action head), cosine + warm-up."""

    lr: float = 6e-4  # backbone, encoders that train, foresight heads
    head_lr: float = 1.5e-4  # action head (DiT / flow)
    weight_decay: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.95)
    warmup_fraction: float = 0.05
    min_lr_fraction: float = 0.1
    grad_clip: float = 1.0
    batch_size: int = 20
    epochs: float = 40.0  # passes over the training frames; max_steps wins when > 0
    max_steps: int = 0
    action_coeff: float = 1.0
    geometry_coeff: float | None = None  # None: the actor's own, GEOMETRY_COEFF (dit 0.1, flow 0.3)
    image_coeff: float = 0.1
    noise_draws: int = 1  # noise draws per sample in the action loss, averaged (DreamVLA: 8)
    flow_time: str = "uniform"  # flow actor's training time distribution: uniform | beta (pi0)
    ema_decay: float = 0.0  # > 0: checkpoints and evaluation use an EMA of the weights (stemvla.recipes.ema)


@dataclass
class EvalConfig:
    """The LIBERO evaluation protocol (also used by ``python -m stemvla.recipes.evaluate``)."""

    suite: str = "libero_object"
    tasks: tuple[int, ...] = (0,)
    num_episodes: int = 50  # init states per task, in "cycle" order from init_state_offset
    init_state_offset: int = 0
    max_steps: int = 0  # 0: the suite's standard limit (SUITE_MAX_STEPS)
    settle_steps: int = 10
    render_mode: str = "default"  # the demos' render mode ("fast" / "lowpoly" for such demos; docs/envs.md)
    hard_reset: bool = False  # rebuild the MuJoCo model at every reset (LIBERO's default; ~5 s each)
    replan_every: int = 4  # env steps executed from each predicted chunk before replanning
    num_envs: int = 1  # parallel envs (torchrl ParallelEnv) per task
    seed: int = 0
    num_videos: int = 3  # episodes per task saved as MP4
    video_fps: int = 20
    video_size: int = 256  # pixels per camera in the videos (rendered apart from the policy's camera_size)
    device: str = "auto"  # auto: the device the policy was trained on if this machine has it, else cpu
    amp: bool = False  # bf16 autocast for inference (slower than fp32 for small models on these CPUs)
    still_history: bool = False  # diagnostic: the policy sees every history frame as the current one
    # own: each task's instruction; swapped: task k's goal and instruction in the scene (init states)
    # of the next evaluated task; blank: an empty instruction (the control for "swapped")
    instruction: str = "own"
    perturbation: str = ""  # LIBERO-PRO: swap (positions) | lan (paraphrase) | object | task; "" = none


@dataclass
class LogConfig:
    """Logging: ``backend`` is ``"csv"`` (default) or ``"wandb"`` (offline unless configured)."""

    backend: str = "csv"
    wandb_project: str = "stemvla"
    wandb_mode: str = "auto"  # auto: online if the user is logged in (WANDB_API_KEY / netrc), else offline
    log_every: int = 10
    progress: bool = True


@dataclass
class TrainConfig:
    """Everything ``python -m stemvla.recipes.offline_bc`` needs."""

    preset: str = "default"
    model: str = "small"  # model preset (stemvla.configs.model)
    actor: str = "dit"  # dit | flow
    model_overrides: dict[str, Any] = field(default_factory=dict)  # filled from model.* keys
    seed: int = 0
    device: str = "auto"  # auto | cpu | cuda | cuda:1
    amp: bool = (
        False  # bf16 autocast; on these CPUs fp32 trains `small` faster (docs/results/training-throughput.md)
    )
    threads: int = 0  # torch threads per process; 0: auto (1 when the cores are oversubscribed)
    compile: bool = False  # torch.compile the blocks' tensor nets (StemVLAPolicy.compile_nets)
    out_dir: str = "runs"
    run_name: str = ""  # default: <preset>-<model>-<actor>-<time>
    init_from: str = ""  # checkpoint (dir) to initialise the weights from (fine-tuning)
    resume: bool = False  # continue run_name's latest checkpoint
    checkpoint_every: int = 200  # steps; a checkpoint is also written at the end
    val_every: int = 200  # steps between validation-loss passes (0: only at the end)
    val_batches: int = 8
    sim_eval_every: int = 0  # steps between periodic simulator evaluations (0: only at the end)
    sim_eval_episodes: int = 5  # held-out init states of the periodic evaluation
    select_by: str = "success"  # success | val_loss | last: which checkpoint BEST links
    final_eval: bool = True
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    log: LogConfig = field(default_factory=LogConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        """Inverse of :meth:`to_dict` (reads a checkpoint's ``config.json["train"]``)."""
        cfg = cls()
        for key, value in _flatten(data).items():
            _set(cfg, key, value, parse=False)
        return cfg


def _flatten(data: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out = {}
    for key, value in data.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict) and key != "model_overrides":
            out.update(_flatten(value, name + "."))
        else:
            out[name] = value
    return out


# ------------------------------------------------------------------------------------------ presets
def _quick() -> TrainConfig:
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
    """``<name>-suite``: the default run's recipe on all 10 tasks of one suite, one policy for all.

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
    """``suite-quick``: a two-task LIBERO-Goal smoke run of the suite path (tiny, minutes)."""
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

# The FSGWP loss weight each actor gets unless ``optim.geometry_coeff`` is set. The DiT keeps the
# paper's 0.1. The flow head's velocity loss pulls on the backbone 2-3x harder than the DiT's
# epsilon loss, so at 0.1 FSGWP keeps a third of its DiT share. On the default run neither weight
# makes the intact flow policy reliable and on the same demos they are level, so 0.3 is kept, not
# shown better (docs/results/flow-actor.md). The DiT at 0.3 is not measured.
GEOMETRY_COEFF = {"dit": 0.1, "flow": 0.3}


def geometry_coeff(cfg: TrainConfig) -> float:
    """The FSGWP loss weight of a run: ``optim.geometry_coeff`` when set, else the actor's own.

    Example:
        >>> geometry_coeff(train_config("default")), geometry_coeff(train_config("default", actor="flow"))
        (0.1, 0.3)
        >>> geometry_coeff(train_config("default", actor="flow", **{"optim.geometry_coeff": "0.1"}))
        0.1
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
def parse_overrides(argv: list[str]) -> dict[str, Any]:
    """``["a.b=1", "c=x"]`` -> ``{"a.b": "1", "c": "x"}`` (values stay strings; typed on apply).

    Example:
        >>> parse_overrides(["optim.lr=1e-3", "--seed=2"])
        {'optim.lr': '1e-3', 'seed': '2'}
    """
    out: dict[str, Any] = {}
    for arg in argv:
        arg = arg.removeprefix("--")
        if "=" not in arg:
            raise ConfigError(f"expected key=value, got {arg!r} (example: optim.lr=3e-4)")
        key, value = arg.split("=", 1)
        out[key.strip()] = value
    return out


def train_config(preset: str = "default", **overrides: Any) -> TrainConfig:
    """A preset with dotted overrides applied (strings are parsed to the field's type)."""
    if preset not in PRESETS:
        raise ConfigError(f"unknown train preset {preset!r}; choose one of {sorted(PRESETS)}")
    return apply_overrides(PRESETS[preset](), overrides)


def apply_overrides(cfg: TrainConfig, overrides: dict[str, Any]) -> TrainConfig:
    """A copy of ``cfg`` with dotted overrides applied (strings are parsed to the field's type).

    Example:
        >>> base = train_config("quick")
        >>> apply_overrides(base, {"seed": "3", "optim.lr": "1e-3"}).seed, base.seed
        (3, 0)
    """
    cfg = copy.deepcopy(cfg)
    for key, value in overrides.items():
        _set(cfg, key, value, parse=True)
    return cfg


def valid_keys(cfg: Any, prefix: str = "") -> list[str]:
    """Every settable dotted key of a config dataclass.

    Example:
        >>> "optim.lr" in valid_keys(TrainConfig())
        True
    """
    out = []
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            out += valid_keys(value, f"{prefix}{f.name}.")
        elif f.name != "model_overrides":
            out.append(prefix + f.name)
    return out


def _set(cfg: TrainConfig, key: str, value: Any, *, parse: bool) -> None:
    if key.startswith("model."):
        cfg.model_overrides[key.removeprefix("model.")] = _literal(value) if parse else value
        return
    if key == "model_overrides":
        cfg.model_overrides = dict(value)
        return
    parts = key.split(".")
    target: Any = cfg
    for i, part in enumerate(parts):
        names = {f.name: f for f in dataclasses.fields(target)}
        if part not in names or (i < len(parts) - 1 and not dataclasses.is_dataclass(getattr(target, part))):
            where = ".".join(parts[:i])
            scope = getattr(cfg, where.split(".")[0]) if where else cfg
            listed = valid_keys(scope, f"{where}." if where else "")
            raise ConfigError(
                f"unknown config key {key!r}; valid keys{' in ' + where if where else ''}: "
                f"{', '.join(listed)}{'' if where else ', model.<model field>'}"
            )
        if i == len(parts) - 1:
            hint = typing.get_type_hints(type(target))[part]
            setattr(target, part, _coerce(key, value, hint) if parse else _restore(value, hint))
        else:
            target = getattr(target, part)


def _literal(text: Any) -> Any:
    if not isinstance(text, str):
        return text
    lowered = text.strip().lower()
    if lowered in ("true", "false"):
        return lowered == "true"
    if lowered in ("none", "null"):
        return None
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def _coerce(key: str, value: Any, hint: Any) -> Any:
    """Parse a CLI string to the annotated type (bool, int, float, str, tuple[int, ...])."""
    raw = _literal(value)
    origin = typing.get_origin(hint)
    try:
        if hint is bool:
            if not isinstance(raw, bool | int):
                raise ValueError
            return bool(raw)
        if hint is int:
            if isinstance(raw, float) and raw.is_integer():
                raw = int(raw)
            if isinstance(raw, bool) or not isinstance(raw, int):
                raise ValueError
            return raw
        if hint is float:
            if isinstance(raw, bool) or not isinstance(raw, int | float):
                raise ValueError
            return float(raw)
        if hint is str:
            return str(value)
        if origin is tuple:
            items = raw if isinstance(raw, tuple | list) else (raw,)
            inner = typing.get_args(hint)[0]
            return tuple(inner(x) for x in items)
        if origin in (types.UnionType, typing.Union):
            return raw
    except (ValueError, TypeError):
        pass
    else:
        return raw
    name = getattr(hint, "__name__", str(hint))
    raise ConfigError(f"config key {key!r}: cannot read {value!r} as {name}")


def _restore(value: Any, hint: Any) -> Any:
    if typing.get_origin(hint) is tuple and isinstance(value, list):
        return tuple(value)
    return value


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
        stemvla.configs.train.ConfigError: config key 'eval.num_envs': expected an integer >= 1, got 0
    """
    for key, (ok, expected) in ranges.items():
        value: Any = cfg
        for part in key.split("."):
            value = getattr(value, part)
        if not ok(value):
            raise ConfigError(f"config key {prefix + key!r}: expected {expected}, got {value!r}")


def check_eval_config(cfg: EvalConfig, prefix: str = "eval.") -> EvalConfig:
    """Range checks of an :class:`EvalConfig` (the suite and task ids are checked against LIBERO by
    :func:`stemvla.recipes.evaluate.check_protocol`)."""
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
        stemvla.configs.train.ConfigError: config key 'optim.batch_size': expected an integer >= 1, got -1
    """
    check_values(cfg, _TRAIN_RANGES)
    if not cfg.data.tasks or any(
        isinstance(t, bool) or not isinstance(t, int) or t < 0 for t in cfg.data.tasks
    ):
        raise ConfigError(f"config key 'data.tasks': expected task ids >= 0, got {tuple(cfg.data.tasks)!r}")
    check_eval_config(cfg.eval)
    return cfg
