"""Typed configuration of :mod:`stemvla.recipes.online_finetune` with the presets ``quick``, ``toy``
and ``libero``.

Sections: ``model`` (what to fine-tune), ``env`` (toy or LIBERO, workers, collector backend),
``algo`` (DPPO loss and advantages), ``train`` (iterations, optimizers, critic warm-up), ``eval``
(held-out greedy success) and ``run`` (run dir, seed, logging). :func:`rl_config` applies dotted
overrides typed by the fields (:mod:`stemvla.configs.cli`); ``model.overrides.<dotted>`` entries
are typed by the model preset's fields. Each field's attribute docstring is its ``--help`` text.

Example:
    >>> cfg = rl_config("quick", **{"model.actor": "flow", "train.iterations": 3})
    >>> cfg.model.actor, cfg.train.iterations, cfg.env.kind
    ('flow', 3, 'toy')
    >>> rl_config("quick", **{"train.iterations": "ten"})
    Traceback (most recent call last):
    ...
    stemvla.configs.cli.ConfigError: train.iterations: expected an int, got 'ten'
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass, field
from typing import Any, Literal

from stemvla.configs import cli
from stemvla.configs.cli import ConfigError

__all__ = [
    "AlgoConfig",
    "EnvConfig",
    "EvalConfig",
    "ModelConfig",
    "RLConfig",
    "RunConfig",
    "TrainConfig",
    "RL_PRESETS",
    "rl_config",
]


@dataclass
class ModelConfig:
    """What to fine-tune and how its sampler explores."""

    init_from: str | None = None
    """An offline_bc run dir or checkpoint file; none builds ``preset`` fresh (with a warning)."""
    preset: Literal["tiny", "small", "paper"] = "tiny"
    """Model preset of a fresh policy."""
    actor: Literal["dit", "flow"] = "dit"
    """Action head of a fresh policy."""
    overrides: dict[str, Any] = field(default_factory=dict)
    """Extra make_stemvla overrides of a fresh policy (``model.overrides.camera_size=64``)."""
    min_std: float = 0.1
    """DPPO std floor, sampling and log-prob."""
    inference_steps: int | None = None
    """Denoising steps for RL and evaluation (none: the policy's own)."""
    rl_eta: float | None = 1.0
    """DiT: DDIM eta of the RL transitions (DPPO trains with eta=1)."""
    flow_noise_method: Literal["fixed", "sde"] = "fixed"
    """Flow actor: ``fixed`` (ReinFlow fixed std) or ``sde`` (Flow-SDE)."""
    flow_noise_std: float = 0.1
    """Flow actor, fixed method: std of each Euler step's noise."""
    flow_min_std: float | None = None
    """Flow actor's std floor (none: ``min_std``)."""
    flow_x0_clip: float | None = 1.5
    """Flow actor: clamp of each step's predicted action (ReinFlow)."""
    flow_noise_level: float = 0.5
    """Flow actor, sde method: noise level."""
    noise_clip: float | None = 3.0
    """Clamp of the standard-normal draws (DPPO)."""
    toy_bc_steps: int = 0
    """Toy env, fresh policy: BC steps on oracle demos first (an imperfect start)."""
    toy_bc_lr: float = 1e-3
    """Learning rate of those BC steps."""
    toy_demo_bias: float = 0.0
    """Offset of the toy demonstrator's actions (suboptimal demos)."""


@dataclass
class EnvConfig:
    """Environment and collector."""

    kind: Literal["toy", "libero"] = "toy"
    """``toy`` (torchrl ToyVLAEnv, tracking mode) or ``libero``."""
    num_workers: int = 1
    """Collector workers."""
    backend: Literal["direct", "process", "ray"] = "direct"
    """torchrl Collector backend: ``direct`` (in process; one batched toy env or one LIBERO worker),
    ``process`` (one process per worker, weights synced after every update) or ``ray`` (needs ray and
    a running cluster, docs/rl.md)."""
    max_decisions: int = 8
    """StepCounter limit, in chunk decisions."""
    reward: Literal["success", "env"] = "success"
    """``success``: 1 at success (sparse); ``env``: the env's own reward (toy: minus the tracking error)."""
    toy_envs: int = 32
    """Toy: batch size of the vectorized ToyVLAEnv per worker."""
    toy_action_dim: int = 2
    """Toy: action dimensions."""
    toy_success_steps: int = 2
    """Toy: consecutive steps within tolerance that count as success."""
    toy_success_tol: float = 0.25
    """Toy: tracking tolerance."""
    task_suite: str = "libero_spatial"
    """LIBERO: suite."""
    task_id: int = 0
    """LIBERO: task id."""
    eval_init_states: int = 10
    """LIBERO: the first k init states are held out for evaluation, the rest train."""
    settle_steps: int = 10
    """LIBERO: no-op steps after reset."""
    max_env_steps: int | None = None
    """LIBERO: episode step limit (none: the suite's standard limit)."""
    render_mode: Literal["default", "fast", "lowpoly"] = "default"
    """LIBERO rendering: ``fast`` has no reflections / MSAA; ``lowpoly`` is fast with decimated meshes."""
    ray_address: str | None = None
    """Ray backend: none starts a local ray; ``auto`` or ``<head>:6379`` joins a running cluster."""
    ray_worker_memory_gb: float = 2.0
    """Ray backend: memory reserved per collector worker."""


@dataclass
class AlgoConfig:
    """Loss and advantages (see :class:`stemvla.objectives.rl.DenoisingPPOLoss`)."""

    advantage: Literal["gae", "grpo"] = "gae"
    """``gae`` (critic) or ``grpo`` (MCAdvantage, critic-free)."""
    gamma: float = 0.99
    """Discount per decision."""
    lmbda: float = 0.95
    """GAE lambda."""
    bootstrap_truncated: bool = False
    """False: a time-out ends the return (failure), no V(s') bootstrap."""
    grpo_size: int = 8
    """GRPO: episodes per group."""
    grpo_mixed_only: bool = False
    """GRPO with the success reward: train only on groups with both successes and failures (DAPO's
    dynamic sampling; a uniform group has zero advantage everywhere)."""
    ft_steps: int | None = None
    """Fine-tuned last denoising steps (none: all)."""
    explore_frozen: bool = True
    """Exploration noise in the frozen steps too (false: their means only)."""
    num_exec_steps: int | None = None
    """Executed chunk prefix per decision (none: the whole chunk)."""
    clip_epsilon: float = 0.01
    """PPO clip of the ratio."""
    clip_epsilon_base: float | None = None
    """DPPO: clip of the earliest denoising step, growing to ``clip_epsilon`` (none: constant)."""
    ratio_level: Literal["step", "chain"] = "step"
    """One ratio per denoising step (DPPO) or per decision on the chain's log-prob (ReinFlow)."""
    log_prob_reduction: Literal["mean", "sum"] = "mean"
    """Reduction of the log-prob over executed steps and action dims."""
    gamma_denoising: float = 1.0
    """DPPO: discount of earlier denoising steps in the loss."""
    entropy_coeff: float = 0.0
    """Weight of the entropy bonus."""
    critic_coeff: float = 0.5
    """Weight of the critic loss."""
    kl_coeff: float = 0.0
    """Weight of the KL anchor to the starting policy's denoising transitions (``loss_kl_ref``; 0: off)."""
    normalize_advantage: bool = True
    """Normalize advantages per minibatch."""
    train_backbone: bool = False
    """Also train the backbone and encoders (false: the action head and critic only)."""


@dataclass
class TrainConfig:
    """Iterations and optimizers."""

    iterations: int = 40
    """Collect-then-update iterations."""
    epochs: int = 4
    """PPO epochs per iteration."""
    minibatch: int = 128
    """Decisions per minibatch."""
    actor_lr: float = 1e-4
    """Learning rate of the actor."""
    critic_lr: float = 1e-3
    """Learning rate of the critic."""
    weight_decay: float = 0.0
    """AdamW weight decay."""
    grad_clip: float = 1.0
    """Gradient-norm clip."""
    critic_warmup: int = 2
    """Iterations that train only the critic (GAE; GRPO has no critic and ignores it)."""
    target_kl: float | None = None
    """Stop an iteration's epochs early above this approximate KL (none: never)."""
    save_every: int = 10
    """Iterations between checkpoints."""


@dataclass
class EvalConfig:
    """Held-out greedy evaluation."""

    episodes: int = 200
    """Greedy episodes per evaluation seed (LIBERO: one per held-out init state; toy: targets)."""
    seeds: int = 1
    """Evaluation seeds: each repeats the ``episodes`` with other policy noise (n = episodes x seeds)."""
    every: int = 10
    """Iterations between evaluations."""
    train_episodes: int = 0
    """Also evaluate on training init states (0: use the rollout success)."""
    num_videos: int = 0
    """LIBERO: MP4s of the first held-out episodes of the before and after evaluations (seed 0)."""
    num_envs: int = 1
    """LIBERO: parallel envs of the greedy evaluation (the toy env is batched anyway)."""


@dataclass
class RunConfig:
    """Run directory, seed, logging: the offline_bc conventions (``out_dir/run_name/checkpoints``)."""

    out_dir: str = "runs/online_finetune"
    """Runs are written to ``out_dir/run_name``."""
    run_name: str = ""
    """Run directory name (default: <preset>-<env>-<actor>-<time>)."""
    resume: bool = False
    """Continue run_name's (or the newest run's) LATEST checkpoint."""
    seed: int = 0
    """Seed of the weights, envs and sampling."""
    log: Literal["csv", "wandb", ""] = "csv"
    """``csv``, ``wandb`` or empty (metrics.jsonl only)."""
    wandb_project: str = "stemvla"
    """W&B project (``log=wandb``)."""
    wandb_mode: Literal["auto", "online", "offline", "disabled"] = "auto"
    """W&B: ``auto`` (``$WANDB_MODE``, else online when logged in, else offline), ``online``, ``offline``
    or ``disabled`` (the CSV logger only)."""
    threads: int | None = None
    """Torch threads (none: torch's default)."""
    device: str = "cpu"
    """Learner and policy inference (``cuda``, ``auto``); the simulators stay on the CPU."""


@dataclass
class RLConfig:
    """Everything ``python -m stemvla.recipes.online_finetune`` needs."""

    preset: str = "toy"
    """The preset this config started from (the first word of the command line)."""
    model: ModelConfig = field(default_factory=ModelConfig)
    """What to fine-tune."""
    env: EnvConfig = field(default_factory=EnvConfig)
    """Environment and collector."""
    algo: AlgoConfig = field(default_factory=AlgoConfig)
    """Loss and advantages."""
    train: TrainConfig = field(default_factory=TrainConfig)
    """Iterations and optimizers."""
    eval: EvalConfig = field(default_factory=EvalConfig)
    """Held-out evaluation."""
    run: RunConfig = field(default_factory=RunConfig)
    """Run dir, seed, logging."""

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RLConfig:
        """Inverse of :meth:`to_dict` (reads a checkpoint's ``config.json["train"]``).

        Example:
            >>> cfg = rl_config("quick", **{"train.iterations": 3})
            >>> RLConfig.from_dict(cfg.to_dict()) == cfg
            True
        """
        return cli.restore(cls(), data)


def _toy() -> RLConfig:
    """The learnability setting (bench/rl_learnability.py, docs/rl.md): ToyVLAEnv tracking mode with a
    sparse success reward, a tiny StemVLA behaviour-cloned for 300 steps on demonstrations biased by
    +0.3 (beyond the 0.25 tolerance, so greedy success starts low), then DPPO-style PPO.

    The imperfection is the demonstrator's bias, not under-training: after the earlier 60 BC steps
    (bias +0.2) the greedy actions spread over the initial noise ``x_K`` by more than the tolerance,
    RL mostly removed a shared offset, and the flow actor, which had almost none, stayed flat
    (docs/results/rl.md)."""
    cfg = RLConfig(preset="toy")
    cfg.model.toy_bc_steps = 300
    cfg.model.toy_bc_lr = 2e-3
    cfg.model.toy_demo_bias = 0.3
    cfg.model.rl_eta = 0.0  # DDIM eta=0 + the 0.1 std floor: eta=1 over 10 coarse steps explores too wildly
    cfg.model.flow_noise_std = 0.05  # 10 Euler steps accumulate the noise: a smaller per-step std
    cfg.model.flow_min_std = 0.05
    cfg.env.max_decisions = 4
    cfg.algo.clip_epsilon = 0.05
    cfg.train.actor_lr = 3e-4
    cfg.train.iterations = 30
    cfg.eval.every = 10
    return cfg


def _quick() -> RLConfig:
    """Smoke preset: a few toy iterations, runs in well under 5 minutes on CPU."""
    cfg = _toy()
    cfg.preset = "quick"
    cfg.model.toy_bc_steps = 20
    cfg.env.toy_envs = 16
    cfg.train.iterations = 4
    cfg.train.epochs = 2
    cfg.train.critic_warmup = 1
    cfg.train.save_every = 2
    cfg.eval.episodes = 32
    cfg.eval.every = 2
    return cfg


def _libero() -> RLConfig:
    """LIBERO fine-tuning of an offline_bc checkpoint (set ``model.init_from``)."""
    cfg = RLConfig(preset="libero")
    cfg.model.preset = "small"
    cfg.env.kind = "libero"
    cfg.env.num_workers = 2
    cfg.env.backend = "process"
    cfg.env.task_suite = "libero_object"
    cfg.env.render_mode = "lowpoly"  # as the default offline_bc run's demos and evaluation
    cfg.algo.num_exec_steps = 2  # each decision runs 2 actions: the default run's replanning interval
    cfg.env.max_decisions = 140  # LIBERO-Object's 280 env steps / 2
    cfg.algo.gamma = 0.999
    cfg.train.iterations = 20
    cfg.train.minibatch = 64
    cfg.train.actor_lr = 3e-5
    cfg.eval.episodes = 10
    cfg.eval.num_envs = 2
    cfg.eval.every = 5
    return cfg


RL_PRESETS = {"toy": _toy, "quick": _quick, "libero": _libero}


def rl_config(preset: str | RLConfig = "toy", **overrides: Any) -> RLConfig:
    """A preset (or a copy of a config) with dotted overrides applied, typed by the fields.

    Example:
        >>> rl_config("libero").env.backend
        'process'
        >>> rl_config("quick", **{"model.overrides.camera_size": "64"}).model.overrides
        {'camera_size': 64}
    """
    if isinstance(preset, RLConfig):
        cfg = copy.deepcopy(preset)  # the overrides below must not reach into the caller's sections
    else:
        if preset not in RL_PRESETS:
            raise ConfigError(f"unknown RL preset {preset!r}; choose one of {', '.join(RL_PRESETS)}")
        cfg = RL_PRESETS[preset]()
    own = {k: v for k, v in overrides.items() if not k.startswith("model.overrides")}
    cfg = cli.apply_overrides(cfg, own)
    rest = {k: v for k, v in overrides.items() if k.startswith("model.overrides")}
    return cli.apply_overrides(cfg, rest, entries={"model.overrides": model_entries(cfg.model.preset)})


def model_entries(preset: str) -> Any:
    """The typing of ``model.overrides.<dotted>`` entries: the fields of model preset ``preset``."""
    from stemvla.policy.config import SHORTCUTS, model_config

    return cli.typed_entries(model_config(preset), "model.overrides.", SHORTCUTS)
