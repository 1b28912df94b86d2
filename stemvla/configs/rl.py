"""Typed configuration of :mod:`stemvla.recipes.online_finetune` with the presets ``quick``, ``toy``
and ``libero``.

Sections: ``model`` (what to fine-tune), ``env`` (toy or LIBERO, workers, collector backend),
``algo`` (DPPO loss and advantages), ``train`` (iterations, optimizers, critic warm-up), ``eval``
(held-out greedy success) and ``run`` (run dir, seed, logging). :func:`rl_config` applies dotted
overrides exactly like :func:`stemvla.policy.config.model_config`.

Example:
    >>> cfg = rl_config("quick", **{"model.actor": "flow", "train.iterations": 3})
    >>> cfg.model.actor, cfg.train.iterations, cfg.env.kind
    ('flow', 3, 'toy')
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass, field
from typing import Any

from stemvla.policy.config import apply_override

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
    """What to fine-tune. ``init_from``: an offline_bc run dir or checkpoint file; ``None`` builds
    ``preset`` fresh (with a warning). ``overrides``: extra :func:`make_stemvla` overrides."""

    init_from: str | None = None
    preset: str = "tiny"
    actor: str = "dit"
    overrides: dict[str, Any] = field(default_factory=dict)
    min_std: float = 0.1  # DPPO std floor, sampling and log-prob
    inference_steps: int | None = None  # denoising steps for RL and evaluation (None: the policy's own)
    rl_eta: float | None = 1.0  # DiT: DDIM eta of the RL transitions (DPPO trains with eta=1)
    flow_noise_method: str = "fixed"  # flow actor: "fixed" (ReinFlow fixed std) | "sde" (Flow-SDE)
    flow_noise_std: float = 0.1
    flow_min_std: float | None = None  # flow actor's std floor (None: min_std)
    flow_x0_clip: float | None = 1.5  # flow actor: clamp of each step's predicted action (ReinFlow)
    flow_noise_level: float = 0.5
    noise_clip: float | None = 3.0  # clamp of the standard-normal draws (DPPO)
    toy_bc_steps: int = 0  # toy env, fresh policy: BC steps on oracle demos first (imperfect start)
    toy_bc_lr: float = 1e-3
    toy_demo_bias: float = 0.0  # offset of the toy demonstrator's actions (suboptimal demos)


@dataclass
class EnvConfig:
    """Environment. ``kind``: ``"toy"`` (torchrl ``ToyVLAEnv``, tracking mode) or ``"libero"``.

    ``backend``: torchrl ``Collector`` backend, ``"direct"`` (in process; one batched toy env or
    one LIBERO worker), ``"process"`` (one process per worker, weights synced after every update)
    or ``"ray"`` (needs ``ray`` and a running cluster, see docs/rl.md).
    """

    kind: str = "toy"
    num_workers: int = 1
    backend: str = "direct"
    max_decisions: int = 8  # StepCounter limit, in chunk decisions
    # "success": 1 at success (sparse); "env": the env's own reward (toy: minus the tracking error)
    reward: str = "success"
    # toy
    toy_envs: int = 32  # batch size of the vectorized ToyVLAEnv per worker
    toy_action_dim: int = 2
    toy_success_steps: int = 2
    toy_success_tol: float = 0.25
    # libero
    task_suite: str = "libero_spatial"
    task_id: int = 0
    eval_init_states: int = 10  # the first k init states are held out for evaluation, the rest train
    settle_steps: int = 10
    max_env_steps: int | None = None  # None: the suite's standard limit
    render_mode: str = "default"  # "fast": no reflections / MSAA; "lowpoly": fast + decimated visual meshes
    # ray backend
    ray_address: str | None = None  # None: a local ray instance; "auto" or "<head>:6379": a running cluster
    ray_worker_memory_gb: float = 2.0  # memory reserved per ray collector worker


@dataclass
class AlgoConfig:
    """Loss and advantages (see :class:`stemvla.objectives.rl.DenoisingPPOLoss`)."""

    advantage: str = "gae"  # "gae" (critic) | "grpo" (MCAdvantage, critic-free)
    gamma: float = 0.99
    lmbda: float = 0.95
    bootstrap_truncated: bool = False  # False: a time-out ends the return (failure), no V(s') bootstrap
    grpo_size: int = 8
    ft_steps: int | None = None  # fine-tuned last denoising steps (None: all)
    explore_frozen: bool = True  # exploration noise in the frozen steps too (False: their means only)
    num_exec_steps: int | None = None  # executed chunk prefix (None: the whole chunk)
    clip_epsilon: float = 0.01
    clip_epsilon_base: float | None = None
    ratio_level: str = "step"
    log_prob_reduction: str = "mean"
    gamma_denoising: float = 1.0
    entropy_coeff: float = 0.0
    critic_coeff: float = 0.5
    normalize_advantage: bool = True
    train_backbone: bool = False


@dataclass
class TrainConfig:
    iterations: int = 40
    epochs: int = 4  # PPO epochs per iteration
    minibatch: int = 128  # decisions per minibatch
    actor_lr: float = 1e-4
    critic_lr: float = 1e-3
    weight_decay: float = 0.0
    grad_clip: float = 1.0
    critic_warmup: int = 2  # iterations that train only the critic
    target_kl: float | None = None  # stop an iteration's epochs early above this approx-KL
    save_every: int = 10


@dataclass
class EvalConfig:
    episodes: int = 200  # greedy episodes per evaluation (held-out init states / seeds)
    every: int = 10
    train_episodes: int = 0  # also evaluate on training init states (0: use rollout success)
    num_envs: int = 1  # LIBERO: parallel envs of the greedy evaluation (the toy env is batched anyway)


@dataclass
class RunConfig:
    """Run directory, seed, logging: the offline_bc conventions (``out_dir/run_name/checkpoints``)."""

    out_dir: str = "runs/online_finetune"
    run_name: str = ""  # default: <preset>-<env>-<actor>-<time>
    resume: bool = False  # continue run_name's (or the newest run's) LATEST checkpoint
    seed: int = 0
    log: str = "csv"  # "csv" | "wandb" | "" (metrics.jsonl only)
    wandb_project: str = "stemvla"
    wandb_mode: str = "auto"  # auto | online | offline | disabled (stemvla.recipes.common.make_logger)
    threads: int | None = None
    device: str = "cpu"  # learner and policy inference ("cuda", "auto"); the simulators stay on the CPU


@dataclass
class RLConfig:
    preset: str = "toy"
    model: ModelConfig = field(default_factory=ModelConfig)
    env: EnvConfig = field(default_factory=EnvConfig)
    algo: AlgoConfig = field(default_factory=AlgoConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    run: RunConfig = field(default_factory=RunConfig)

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
        cfg = cls()
        _fill(cfg, data)
        return cfg


def _fill(section: Any, data: dict[str, Any]) -> None:
    """Set ``section``'s fields from ``data``, recursing into nested sections (dict fields are leaves)."""
    for key, value in data.items():
        current = getattr(section, key, None) if isinstance(key, str) else None
        if isinstance(value, dict) and dataclasses.is_dataclass(current):
            _fill(current, value)
        else:
            apply_override(section, key, value)  # KeyError naming the field for a key that is gone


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
    """A preset with dotted overrides applied (``"train.iterations": 10``).

    Example:
        >>> rl_config("libero").env.backend
        'process'
    """
    if isinstance(preset, RLConfig):
        cfg = copy.deepcopy(preset)  # the overrides below must not reach into the caller's sections
    else:
        if preset not in RL_PRESETS:
            raise ValueError(f"unknown RL preset {preset!r}; choose one of {sorted(RL_PRESETS)}")
        cfg = RL_PRESETS[preset]()
    for key, value in overrides.items():
        apply_override(cfg, key, value)
    return cfg
