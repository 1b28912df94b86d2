"""On-policy RL fine-tuning (DPPO-style PPO over the denoising chain) of a StemVLA policy.

``python -m stemvla.recipes.online_finetune [preset] [config=FILE] [key=value ...]`` (or
``stemvla-finetune``) with presets ``quick`` (toy, < 5 min on CPU), ``toy`` (the learnability
setting) and ``libero``; keys are dotted fields of :class:`stemvla.configs.rl.RLConfig`
(``model.init_from=runs/offline_bc/x env.num_workers=2``); ``--help`` lists them all.

Loop, per iteration: the torchrl ``Collector`` (``direct``, ``process`` or ``ray`` backend) gathers
``workers x envs x max_decisions`` chunk decisions with the stochastic RL sampler
(:class:`~stemvla.modules.actors.ChainActor`, one outer env step = one chunk via ``MultiAction``,
sparse success reward via ``SuccessReward``); latents and critic values are computed once
(:func:`~stemvla.objectives.rl.add_values`), then GAE over decisions (or GRPO group advantages),
``epochs`` passes of :class:`~stemvla.objectives.rl.DenoisingPPOLoss` (critic only for the first
``critic_warmup`` iterations), and the new weights are pushed to the collector workers. Each batch
starts from envs reset and seeded from ``(seed, iteration)`` and a collection that raises is redone
on a rebuilt collector (:class:`~stemvla.recipes.collection.SeededCollection`). Greedy
success is measured on held-out init states (LIBERO: the first ``eval_init_states`` of the task's
list, never used for training; toy: a disjoint seed stream) before, during and after training.

Example:
    >>> from stemvla.configs.rl import rl_config
    >>> from stemvla.recipes.online_finetune import build_policy
    >>> policy = build_policy(rl_config("quick"))  # doctest: +SKIP
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.util
import json
import math
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.envs import Compose, SerialEnv, StepCounter, SuccessReward, ToyVLAEnv, TransformedEnv
from torchrl.objectives.value import GAE
from tqdm.auto import tqdm

from stemvla import keys, make_stemvla
from stemvla import training as common
from stemvla.configs import cli
from stemvla.configs.rl import RL_PRESETS, RLConfig, rl_config
from stemvla.modules.actors import ChainActor, DiTActor, FlowMatchingActor
from stemvla.modules.critic import ValueHead
from stemvla.objectives.rl import DenoisingPPOLoss, add_values, group_advantage
from stemvla.policy import StemVLAConfig
from stemvla.recipes.collection import SeededCollection
from stemvla.recipes.evaluate import wilson_interval

__all__ = [
    "DECISION_COUNT",
    "ENV_STEPS",
    "build_policy",
    "configure_actor",
    "evaluate",
    "executed_prefix",
    "first_episode_success",
    "main",
    "make_env_factory",
    "parse_overrides",
    "toy_model_overrides",
    "train",
    "wilson_interval",
]


# --------------------------------------------------------------------------------------------------
# policy
# --------------------------------------------------------------------------------------------------
def toy_model_overrides(action_dim: int) -> dict[str, Any]:
    """:func:`make_stemvla` overrides that make a policy read ``ToyVLAEnv``'s keys.

    The toy env writes ``("observation","image")`` uint8 ``[3,16,16]`` (the image encoder resizes it
    to its input size), ``("observation","state")`` ``[2 A]`` (last action, target) and the
    instruction; it has no wrist camera and no history, so those are switched off.

    Example:
        >>> toy_model_overrides(2)["state_dim"]
        4
    """
    return {
        "action_dim": action_dim,
        "state_dim": 2 * action_dim,
        "use_history": False,
        "use_fsgwp": False,
        "use_pixel_head": False,
        "image.use_wrist": False,
    }


def configure_actor(actor: nn.Module, cfg: RLConfig) -> None:
    """Apply the RL sampler settings of ``cfg.model`` (std floor, noise clip, inference steps, DDIM
    eta for the DiT, the noise method for the flow actor) to an actor, in place, and validate them.

    Example:
        >>> policy = make_stemvla("tiny")
        >>> configure_actor(policy.actor, rl_config("toy", **{"model.min_std": 0.05}))
        >>> policy.actor.min_std
        0.05
    """
    m = cfg.model
    actor.min_std = float(m.min_std)
    actor.noise_clip = m.noise_clip
    if m.inference_steps is not None:
        actor.num_inference_steps = int(m.inference_steps)
    if isinstance(actor, DiTActor):
        actor.rl_eta = m.rl_eta
    elif isinstance(actor, FlowMatchingActor):
        actor.min_std = float(m.min_std if m.flow_min_std is None else m.flow_min_std)
        actor.noise_method = m.flow_noise_method
        actor.noise_std = float(m.flow_noise_std)
        actor.noise_level = float(m.flow_noise_level)
    actor._validate()


def build_policy(cfg: RLConfig, *, pretrain: bool = True) -> nn.Module:
    """The policy to fine-tune: from ``model.init_from`` (an offline_bc run) or fresh (with a warning;
    on the toy env followed by ``model.toy_bc_steps`` of BC unless ``pretrain=False``)."""
    m = cfg.model
    if m.init_from:
        policy = common.load_policy(m.init_from)
        _warn_render_mode_mismatch(cfg)
    else:
        warnings.warn(
            f"online_finetune: model.init_from is not set, fine-tuning a fresh {m.preset!r} StemVLA "
            "(DPPO is meant to fine-tune a behaviour-cloned policy)",
            stacklevel=2,
        )
        overrides = dict(m.overrides)
        if cfg.env.kind == "toy":
            overrides = {**toy_model_overrides(cfg.env.toy_action_dim), **overrides}
        policy = make_stemvla(m.preset, actor=m.actor, **overrides)
        if cfg.env.kind == "toy" and m.toy_bc_steps and pretrain:
            toy_behaviour_cloning(policy, cfg, steps=m.toy_bc_steps)
    configure_actor(policy.actor, cfg)
    return policy


def toy_demos(cfg: RLConfig, batch: int, generator: torch.Generator) -> TensorDictBase:
    """Demonstrations for ``ToyVLAEnv`` (tracking mode): the chunk repeats the target, shifted by
    ``model.toy_demo_bias`` (a suboptimal demonstrator, so BC alone stays imperfect).

    Example:
        >>> td = toy_demos(rl_config("quick"), 3, torch.Generator().manual_seed(0))
        >>> bias = rl_config("quick").model.toy_demo_bias
        >>> bool(torch.allclose(td["vla_action", "chunk"][:, 0], td["observation", "state"][:, 2:] + bias))
        True
    """
    from tensordict import NonTensorStack, TensorDict

    a = cfg.env.toy_action_dim
    n = model_chunk_size(cfg)
    target = torch.rand(batch, a, generator=generator) - 0.5
    last = torch.where(
        torch.rand(batch, 1, generator=generator) < 0.5,
        torch.zeros(batch, a),
        target + 0.3 * torch.randn(batch, a, generator=generator),
    )
    image = torch.randint(0, 256, (batch, 3, 16, 16), generator=generator, dtype=torch.uint8)
    return TensorDict(
        {
            keys.IMAGE: image,
            keys.STATE: torch.cat([last, target], -1),
            keys.INSTRUCTION: NonTensorStack(*[_TOY_INSTRUCTION] * batch),
            keys.ACTION_CHUNK: (target + cfg.model.toy_demo_bias)[:, None, :].expand(batch, n, a).clone(),
        },
        batch_size=[batch],
    )


_TOY_INSTRUCTION = "push the T-shaped block onto the target"


def model_chunk_size(cfg: RLConfig) -> int:
    from stemvla.policy import model_config

    return model_config(cfg.model.preset, **cfg.model.overrides).chunk_size


def toy_behaviour_cloning(policy: nn.Module, cfg: RLConfig, *, steps: int, batch: int = 64) -> list[float]:
    """A short BC stand-in for offline_bc on the toy env: ``steps`` Adam steps on oracle demos.

    Few steps leave an imperfect policy (the fine-tuning starting point DPPO is designed for).
    """
    from stemvla.objectives.stemvla_loss import StemVLALoss

    gen = torch.Generator().manual_seed(cfg.run.seed + 123)
    loss_fn = StemVLALoss(policy)
    params = [p for p in policy.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=cfg.model.toy_bc_lr, fused=common.fused_adamw_ok(params))
    losses = []
    policy.train()
    for _ in range(int(steps)):
        out = loss_fn(toy_demos(cfg, batch, gen))
        opt.zero_grad(set_to_none=True)
        out["loss_action"].backward()
        opt.step()
        losses.append(float(out["loss_action"].detach()))
    return losses


def executed_prefix(policy: nn.Module, cfg: RLConfig) -> nn.Module:
    """``policy`` followed by :class:`~stemvla.envs.chunking.ChunkPrefix` when ``algo.num_exec_steps`` is
    shorter than the chunk: each decision then runs that many actions in the env (the replanning
    interval the offline policy was evaluated with), and the loss averages over the same prefix."""
    from tensordict.nn import TensorDictSequential

    from stemvla.envs.chunking import ChunkPrefix

    m = cfg.algo.num_exec_steps
    if m is None or m >= policy.config.chunk_size:
        return policy
    return TensorDictSequential(policy, ChunkPrefix(m))


def _warn_render_mode_mismatch(cfg: RLConfig) -> None:
    """Warn when a LIBERO env renders in another mode than the offline_bc run evaluated in."""
    saved = (
        common.read_checkpoint_config(cfg.model.init_from).get("train") or {}
    )  # None: not an offline_bc run
    mode = (saved.get("eval") or {}).get("render_mode")
    if cfg.env.kind == "libero" and mode is not None and mode != cfg.env.render_mode:
        warnings.warn(
            f"online_finetune: {cfg.model.init_from} was evaluated on {mode!r} frames but env.render_mode="
            f"{cfg.env.render_mode!r}; the policy sees other images than it learned from "
            f"(set env.render_mode={mode} to match, docs/envs.md)",
            stacklevel=3,
        )


def policy_model_config(cfg: RLConfig) -> StemVLAConfig:
    """The model config the run will fine-tune (read from ``init_from``'s ``config.json`` if given)."""
    from stemvla.policy import model_config, resolve_config

    if cfg.model.init_from:
        return StemVLAConfig.from_dict(common.read_checkpoint_config(cfg.model.init_from)["model"])
    overrides = dict(cfg.model.overrides)
    if cfg.env.kind == "toy":
        overrides = {**toy_model_overrides(cfg.env.toy_action_dim), **overrides}
    return resolve_config(model_config(cfg.model.preset, actor=cfg.model.actor, **overrides))


# --------------------------------------------------------------------------------------------------
# environments
# --------------------------------------------------------------------------------------------------
def _toy_env(cfg: RLConfig, *, seed: int, batch: int) -> TransformedEnv:
    e = cfg.env
    kw = dict(
        action_dim=e.toy_action_dim,
        state_dim=2 * e.toy_action_dim,
        success_steps=e.toy_success_steps,
        success_tol=e.toy_success_tol,
    )
    if cfg.algo.advantage == "grpo":  # GRPO groups: each env replays its target grpo_size times
        fns = [
            functools.partial(
                ToyVLAEnv,
                group_repeats=cfg.algo.grpo_size,
                group_id_offset=(seed + i) * 10**6,
                seed=seed + i,
                **kw,
            )
            for i in range(batch)
        ]
        base = SerialEnv(batch, fns)
    else:
        base = ToyVLAEnv(batch_size=[batch], seed=seed, **kw)
    return TransformedEnv(base, Compose(inner_step_counter(), *decision_transforms(cfg)))


ENV_STEPS = "env_steps"  # inner (simulator) step counter; next - current = actions run by a decision


def inner_step_counter() -> StepCounter:
    """Counts simulator steps inside the chunk macro-step (placed before ``MultiAction``)."""
    return StepCounter(step_count_key=ENV_STEPS, truncated_key="env_steps_truncated", update_done=False)


REWARDS = ("success", "env")
DECISION_COUNT = "decision_count"  # chunk decisions since reset (the episode limit counts these)


def decision_transforms(cfg: RLConfig) -> list:
    """Chunk macro-step, sparse success reward (``env.reward="env"``: the env's own), episode limit in
    decisions (after the per-step ones).

    The decision counter has its own key: LIBERO's frame history already keeps a per-step
    ``"step_count"`` below the macro step, and sharing that key made ``max_decisions`` count
    simulator steps (episodes cut at 35 of LIBERO-Object's 280 steps)."""
    from stemvla.envs.chunking import macro_step

    counter = StepCounter(max_steps=cfg.env.max_decisions, step_count_key=DECISION_COUNT)
    if cfg.env.reward not in REWARDS:
        raise common.RecipeError(f"env.reward must be one of {REWARDS}, got {cfg.env.reward!r}")
    reward = [SuccessReward()] if cfg.env.reward == "success" else []  # "env": keep the env's reward
    return [macro_step(), *reward, counter]


def libero_init_ids(cfg: RLConfig, split: str) -> list[int]:
    """Held-out init states: ``eval`` = the task's first ``env.eval_init_states`` ids, ``train`` = the rest.

    Example:
        >>> libero_init_ids(rl_config("libero"), "eval")
        [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
    """
    k, total = cfg.env.eval_init_states, 50
    if not 0 < k < total:
        raise common.RecipeError(f"env.eval_init_states must be in [1, {total - 1}], got {k}")
    return list(range(k)) if split == "eval" else list(range(k, total))


def _libero_env(cfg: RLConfig, *, split: str, worker: int) -> TransformedEnv:
    from stemvla.envs.libero import make_libero_env

    e = cfg.env
    mcfg = policy_model_config(cfg)
    return make_libero_env(
        e.task_suite,
        e.task_id,
        image_size=mcfg.camera_size,
        wrist_camera=mcfg.image.use_wrist,
        history=mcfg.history_len if mcfg.use_history else None,
        init_state_mode="cycle" if split == "eval" else "random",
        init_state_ids=libero_init_ids(cfg, split),
        max_episode_steps=e.max_env_steps,
        settle_steps=e.settle_steps,
        seed=cfg.run.seed * 1000 + worker + (10**6 if split == "eval" else 0),
        render_mode=e.render_mode,
        wrist_every=cfg.algo.num_exec_steps or mcfg.chunk_size,  # the policy sees only decision frames
        transforms=[inner_step_counter(), *decision_transforms(cfg)],
    )


def make_env_factory(
    cfg: RLConfig, *, split: str = "train", worker: int = 0, batch: int | None = None
) -> Callable:
    """A picklable zero-argument env constructor (for collector workers).

    ``split="train"`` and ``"eval"`` never share init states: LIBERO splits the task's init-state list,
    the toy env uses disjoint seed streams (its targets are continuous draws).

    Example:
        >>> env = make_env_factory(rl_config("quick"), batch=2)()
        >>> env.reset()["observation", "state"].shape
        torch.Size([2, 4])
    """
    if cfg.env.kind == "toy":
        seed = cfg.run.seed * 1000 + worker + (10**6 if split == "eval" else 0)
        n = cfg.env.toy_envs if batch is None else batch
        return functools.partial(_toy_env, cfg, seed=seed, batch=n)
    if cfg.env.kind == "libero":
        return functools.partial(_libero_env, cfg, split=split, worker=worker)
    raise ValueError(f"env.kind must be 'toy' or 'libero', got {cfg.env.kind!r}")


def make_collector(cfg: RLConfig, policy: nn.Module) -> Any:
    """torchrl ``Collector`` over ``env.num_workers`` workers with the configured backend."""
    from torchrl.collectors import Collector

    e = cfg.env
    per_worker = (e.toy_envs if e.kind == "toy" else 1) * e.max_decisions
    frames = per_worker * e.num_workers
    common_kw: dict[str, Any] = dict(frames_per_batch=frames, total_frames=-1)
    device = common.resolve_device(cfg.run.device)
    if device.type != "cpu":  # envs on the CPU, the policy where the learner is, batches back on the CPU
        common_kw.update(policy_device=device, env_device="cpu", storing_device="cpu")
    if e.backend == "direct":
        if e.num_workers != 1:
            raise ValueError("env.backend='direct' runs one worker; use 'process' for env.num_workers > 1")
        return Collector(make_env_factory(cfg)(), policy, auto_register_policy_transforms=False, **common_kw)
    factories = [make_env_factory(cfg, worker=i) for i in range(e.num_workers)]
    if e.backend == "process":
        from torchrl.weight_update import SharedMemWeightSyncScheme

        return Collector(
            factories,
            policy,
            backend="process",
            num_collectors=e.num_workers,
            sync=True,
            auto_register_policy_transforms=False,
            # workers keep a private copy that only update_policy_weights_() (after each PPO update)
            # replaces, so no rollout reads half-updated weights (torchrl's default from v0.16)
            weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)},
            **common_kw,
        )
    if e.backend == "ray":
        try:
            import ray  # noqa: F401
        except ImportError as err:
            raise ImportError(
                "env.backend='ray' needs `pip install ray` and a cluster (see docs/rl.md)"
            ) from err
        return Collector(
            factories,
            policy,
            backend="ray",
            num_collectors=e.num_workers,
            sync=True,  # on-policy: every batch comes from the weights of the last update
            ray_init_config={"address": e.ray_address, "ignore_reinit_error": True},
            remote_configs={"num_cpus": 1, "memory": int(e.ray_worker_memory_gb * 1024**3)},
            # RayCollector stops at total_frames and reads -1 as "none at all", not "endless"
            **{**common_kw, "total_frames": frames * (cfg.train.iterations + 1)},
        )
    raise ValueError(f"env.backend must be 'direct', 'process' or 'ray', got {e.backend!r}")


# --------------------------------------------------------------------------------------------------
# evaluation
# --------------------------------------------------------------------------------------------------
def first_episode_success(rollout: TensorDictBase) -> torch.Tensor:
    """Per env (``[N, T]`` rollout), whether its first episode ended in success.

    Example:
        >>> from tensordict import TensorDict
        >>> done = torch.tensor([[False, True, True], [False, False, True]]).unsqueeze(-1)
        >>> succ = torch.tensor([[False, True, False], [False, False, False]]).unsqueeze(-1)
        >>> first_episode_success(TensorDict({"next": {"done": done, "success": succ}}, [2, 3])).tolist()
        [True, False]
    """
    if rollout.ndim == 1:
        rollout = rollout.unsqueeze(0)
    done = rollout.get(("next", "done")).reshape(*rollout.shape[:2], -1).any(-1)
    succ = rollout.get(("next", keys.SUCCESS)).reshape(*rollout.shape[:2], -1).any(-1)
    t = rollout.shape[1]
    first = torch.where(
        done.any(-1), done.float().argmax(-1), torch.full_like(done[:, 0], t - 1, dtype=torch.long)
    )
    return succ.gather(-1, first[:, None]).squeeze(-1)


@torch.no_grad()
def evaluate(cfg: RLConfig, policy: nn.Module, *, split: str = "eval", episodes: int | None = None) -> dict:
    """Greedy success on ``split`` (held-out by default): ``{"success", "n", "ci95"}``.

    ``policy`` is the greedy :class:`~stemvla.policy.StemVLAPolicy` (it writes whole chunks).
    The toy env runs all episodes as one batch with a fixed seed (the same targets and initial noises
    every call, so before/after numbers are paired). LIBERO runs offline evaluation's protocol
    (:func:`stemvla.recipes.evaluate.rollout_task`: ``cycle`` over the split's init states from its
    first, replanning every ``algo.num_exec_steps`` steps, ``eval.num_envs`` parallel envs, seeded by
    ``run.seed``), so the numbers compare with ``python -m stemvla.recipes.evaluate`` on those states.
    """
    n = cfg.eval.episodes if episodes is None else int(episodes)
    was_training = policy.training
    policy.eval()
    try:
        if cfg.env.kind == "toy":
            from stemvla.recipes.evaluate import InferencePolicy

            env = make_env_factory(cfg, split=split, batch=n)()
            with torch.random.fork_rng():  # the same initial noises x_K at every evaluation
                torch.manual_seed(cfg.run.seed + 999)
                # InferencePolicy moves the env's CPU inputs to the policy's device
                actor = InferencePolicy(executed_prefix(policy, cfg), amp=False)
                roll = env.rollout(cfg.env.max_decisions, actor, break_when_any_done=False)
            succ = first_episode_success(roll)
        else:
            with torch.random.fork_rng():
                succ = torch.tensor([r.success for r in _libero_episodes(cfg, policy, split, n)])
    finally:
        policy.train(was_training)
    k = int(succ.sum())
    return {"success": k / max(n, 1), "n": n, "successes": k, "ci95": list(wilson_interval(k, n))}


def _check_libero_episodes(cfg: RLConfig, split: str, n: int) -> list[int]:
    """The split's init-state ids; a :class:`RecipeError` if ``n`` episodes (one per state) do not fit."""
    ids = libero_init_ids(cfg, split)
    if n > len(ids):
        raise common.RecipeError(
            f"eval: {n} episodes asked on the {split!r} init states, which are only {len(ids)} "
            f"(ids {ids[0]}..{ids[-1]}, env.eval_init_states={cfg.env.eval_init_states}); "
            "raise or lower env.eval_init_states, or lower the episodes"
        )
    return ids


def _libero_episodes(cfg: RLConfig, policy: nn.Module, split: str, n: int) -> list:
    from stemvla.configs.train import EvalConfig as Protocol
    from stemvla.recipes.evaluate import rollout_task

    e = cfg.env
    ids = _check_libero_episodes(cfg, split, n)
    protocol = Protocol(
        suite=e.task_suite,
        tasks=(e.task_id,),
        num_episodes=n,
        init_state_offset=ids[0],
        max_steps=e.max_env_steps or 0,
        settle_steps=e.settle_steps,
        render_mode=e.render_mode,
        replan_every=cfg.algo.num_exec_steps or policy.config.chunk_size,
        num_envs=cfg.eval.num_envs,
        seed=cfg.run.seed,
        num_videos=0,
    )
    return rollout_task(policy, protocol, e.task_id, progress=False)


# --------------------------------------------------------------------------------------------------
# training
# --------------------------------------------------------------------------------------------------
def _rollout_stats(batch: TensorDictBase) -> dict[str, float]:
    done = batch.get(("next", "done")).reshape(-1)
    succ = batch.get(("next", keys.SUCCESS)).reshape(-1) & done
    episodes = int(done.sum())
    reward = batch.get(("next", "reward")).float()
    return {
        "rollout/episodes": float(episodes),
        "rollout/success": float(succ.sum()) / episodes if episodes else float("nan"),
        "rollout/reward": float(reward.mean()),
        # reward per finished episode (sparse success: the success rate; a cut-off episode's part counts)
        "rollout/return": float(reward.sum()) / episodes if episodes else float("nan"),
    }


def _update(
    loss: DenoisingPPOLoss,
    data: TensorDictBase,
    opt_actor: torch.optim.Optimizer,
    opt_critic: torch.optim.Optimizer | None,
    cfg: RLConfig,
    *,
    actor_step: bool,
    generator: torch.Generator,
) -> dict[str, float]:
    t = cfg.train
    sums: dict[str, float] = {}
    count = 0
    n = data.shape[0]
    for _ in range(t.epochs):
        perm = torch.randperm(n, generator=generator)
        kl_stop = False
        for start in range(0, n, t.minibatch):
            mb = data[perm[start : start + t.minibatch]]
            out = loss(mb)
            total = out["loss_critic"] if "loss_critic" in out.keys() else 0.0
            if actor_step:
                total = total + out["loss_objective"] + out["loss_entropy"]
            opt_actor.zero_grad(set_to_none=True)
            if opt_critic is not None:
                opt_critic.zero_grad(set_to_none=True)
            if torch.is_tensor(total) and total.requires_grad:
                total.backward()
                if actor_step:
                    nn.utils.clip_grad_norm_(loss.actor_parameters(), t.grad_clip)
                    opt_actor.step()
                if opt_critic is not None:
                    nn.utils.clip_grad_norm_(loss.critic_parameters(), t.grad_clip)
                    opt_critic.step()
            for k, v in out.items():
                sums[k] = sums.get(k, 0.0) + float(v.detach())
            count += 1
            if actor_step and t.target_kl is not None and float(out["approx_kl"]) > t.target_kl:
                kl_stop = True
                break
        if kl_stop:
            break
    return {f"train/{k}": v / max(count, 1) for k, v in sums.items()}


class _Metrics:
    """Scalars to the shared recipe logger (torchrl CSV/wandb, :func:`stemvla.training.make_logger`,
    which also logs the full config to W&B) plus a ``metrics.jsonl`` copy in the run dir."""

    def __init__(self, run_dir: Path, cfg: RLConfig) -> None:
        from stemvla.configs.train import LogConfig

        r = cfg.run
        self.path = run_dir / "metrics.jsonl"
        log_cfg = LogConfig(backend=r.log, wandb_project=r.wandb_project, wandb_mode=r.wandb_mode)
        self.logger = common.make_logger(log_cfg, run_dir, config=cfg) if r.log else None

    def log(self, metrics: dict[str, Any], step: int) -> None:
        row = {k: v for k, v in metrics.items() if isinstance(v, int | float) and not isinstance(v, bool)}
        with self.path.open("a") as f:
            f.write(json.dumps({"step": step, **row}) + "\n")
        if self.logger is not None:
            for k, v in row.items():
                if math.isfinite(v):
                    self.logger.log_scalar(k.replace("/", "_"), float(v), step=step)

    def close(self) -> None:
        if self.logger is not None:
            common.close_logger(self.logger)


# The PNG curves of a run: file -> (title, y label, the metrics.jsonl keys drawn)
CURVES = {
    "success.png": ("greedy and rollout success", "success rate", ("eval/success", "rollout/success")),
    "return.png": ("return per finished episode", "return", ("rollout/return",)),
    "ratio.png": ("PPO ratio", "ratio", ("train/ratio", "train/clip_fraction")),
    "kl.png": ("approximate KL", "approx KL", ("train/approx_kl",)),
    "value_loss.png": ("critic", "loss", ("train/loss_critic",)),
}


def plot_metrics(run_dir: Path) -> list[Path]:
    r"""Write the :data:`CURVES` PNGs from ``metrics.jsonl`` (whatever the logger backend); returns them.

    Example:
        >>> import tempfile
        >>> d = Path(tempfile.mkdtemp()); _ = (d / "metrics.jsonl").write_text('{"step": 1, "train/ratio": 1.0}\n')
        >>> [p.name for p in plot_metrics(d)]
        ['ratio.png']
    """
    series = common.read_jsonl_scalars(run_dir / "metrics.jsonl")
    written = []
    for name, (title, ylabel, names) in CURVES.items():
        path = common.plot_curves(
            {k: series.get(k, []) for k in names}, run_dir / name, title=title, ylabel=ylabel
        )
        written += [path] if path is not None else []
    return written


def resolve_run_dir(cfg: RLConfig) -> Path:
    """``run.out_dir/run.run_name`` (offline_bc's convention); ``resume`` picks the newest run with a
    checkpoint when no name is given."""
    r = cfg.run
    name = common.resume_run_name(r.out_dir, r.run_name, name_key="run.run_name") if r.resume else r.run_name
    if not name:
        name = f"{cfg.preset}-{cfg.env.kind}-{cfg.model.actor}-{time.strftime('%Y%m%d-%H%M%S')}"
    return common.make_run_dir(r.out_dir, name)


RL_STATE_FILE = "rl_state.pt"
# Keys that name or steer the run rather than what it trains; resume does not report them as changed.
_RUN_KEYS = (
    "run.resume", "run.run_name", "run.out_dir", "run.threads", "run.device", "run.log", "run.wandb_mode",
)  # fmt: skip


def _checkpoint(run_dir: Path, it: int, parts: dict[str, Any], cfg: RLConfig, history: dict) -> Path:
    """offline_bc's checkpoint directory (policy safetensors + config + trainer state) plus
    ``rl_state.pt`` (critic, frozen copy, both optimizers), written in one atomic directory; ``LATEST``
    moves once it is complete."""
    state = {
        "critic": None if parts["critic"] is None else parts["critic"].state_dict(),
        "frozen": None if parts["chain_actor"].frozen is None else parts["chain_actor"].frozen.state_dict(),
        "opt_actor": parts["opt_actor"].state_dict(),
        "opt_critic": None if parts["opt_critic"] is None else parts["opt_critic"].state_dict(),
    }
    path = common.save_checkpoint(
        run_dir / "checkpoints" / f"step_{it:06d}",
        parts["policy"],
        train_config=cfg,
        trainer_state={"step": it, "iteration": it, "history": history},
        extra_files={
            RL_STATE_FILE: functools.partial(torch.save, state),
            common.RNG_FILE: functools.partial(torch.save, common.capture_rng({"minibatch": parts["gen"]})),
        },
    )
    common.set_pointer(run_dir, common.LATEST, path, step=it)
    common.prune_checkpoints(run_dir, keep=2)
    return path


def _resume(run_dir: Path, cfg: RLConfig, parts: dict[str, Any], device: torch.device) -> tuple[int, dict]:

    ckpt = common.resolve_checkpoint(run_dir, prefer=common.LATEST)
    saved = common.read_checkpoint_config(ckpt).get("train")
    common.report_config_changes("online_finetune", ckpt, saved, cfg.to_dict(), ignore=_RUN_KEYS)
    common.load_weights(parts["policy"], ckpt / common.MODEL_FILE, device=str(device))
    state = common.load_state_file(ckpt / RL_STATE_FILE)
    if parts["critic"] is not None:
        parts["critic"].load_state_dict(state["critic"])
        parts["opt_critic"].load_state_dict(state["opt_critic"])
    if parts["chain_actor"].frozen is not None:
        parts["chain_actor"].frozen.load_state_dict(state["frozen"])
    parts["opt_actor"].load_state_dict(state["opt_actor"])
    trainer = json.loads((ckpt / common.TRAINER_FILE).read_text())
    if (ckpt / common.RNG_FILE).is_file():
        common.restore_rng(common.load_state_file(ckpt / common.RNG_FILE), {"minibatch": parts["gen"]})
    elif "rng" in trainer:  # written before RNG_FILE: the CPU generators only
        common.set_rng_state(trainer["rng"])
    print(f"[online_finetune] resumed from {ckpt} at iteration {trainer['iteration']}", flush=True)
    return int(trainer["iteration"]), dict(trainer.get("history", {}))


def _check_config(cfg: RLConfig) -> None:
    a, e = cfg.algo, cfg.env
    checks = [
        (a.advantage in ("gae", "grpo"), f"algo.advantage must be 'gae' or 'grpo', got {a.advantage!r}"),
        (e.kind in ("toy", "libero"), f"env.kind must be 'toy' or 'libero', got {e.kind!r}"),
        (
            e.backend in ("direct", "process", "ray"),
            f"env.backend must be direct, process or ray, got {e.backend!r}",
        ),
        (e.num_workers >= 1, f"env.num_workers must be >= 1, got {e.num_workers}"),
        (
            e.backend != "direct" or e.num_workers == 1,
            "env.backend=direct runs one worker; use process for more",
        ),
        (cfg.train.iterations >= 0 and cfg.train.epochs >= 1, "train.iterations >= 0 and train.epochs >= 1"),
        (cfg.train.minibatch >= 1, f"train.minibatch must be >= 1, got {cfg.train.minibatch}"),
        (cfg.eval.episodes >= 1, f"eval.episodes must be >= 1, got {cfg.eval.episodes}"),
        (cfg.eval.num_envs >= 1, f"eval.num_envs must be >= 1, got {cfg.eval.num_envs}"),
        (cfg.run.log in ("csv", "wandb", ""), f"run.log must be csv, wandb or '', got {cfg.run.log!r}"),
        (
            cfg.run.wandb_mode in common.WANDB_MODES,
            f"run.wandb_mode must be one of {', '.join(common.WANDB_MODES)}, got {cfg.run.wandb_mode!r}",
        ),
    ]
    for ok, msg in checks:
        if not ok:
            raise common.RecipeError(msg)
    if e.kind == "libero":  # before the run dir fills: both evaluations need one init state per episode
        from stemvla.recipes.evaluate import check_suite_tasks

        check_suite_tasks(e.task_suite, (e.task_id,), key="env.task_suite", tasks_key="env.task_id")
        _check_libero_episodes(cfg, "eval", cfg.eval.episodes)
        _check_libero_episodes(cfg, "train", cfg.eval.train_episodes)
    if e.backend == "ray" and importlib.util.find_spec("ray") is None:
        raise common.RecipeError(
            "env.backend=ray needs `pip install ray` and a running cluster (see docs/rl.md)"
        )


def train(cfg: RLConfig, *, log_fn: Callable[[dict], None] | None = None) -> dict[str, Any]:
    """Run the recipe; returns a summary with held-out (and training) greedy success before/after."""
    _check_config(cfg)
    if cfg.run.threads:
        torch.set_num_threads(int(cfg.run.threads))
    common.seed_everything(cfg.run.seed)
    run_dir = resolve_run_dir(cfg)
    common.atomic_write_text(run_dir / "rl_config.json", json.dumps(cfg.to_dict(), indent=2, default=str))
    metrics = _Metrics(run_dir, cfg)
    a, t = cfg.algo, cfg.train

    device = common.resolve_device(cfg.run.device)
    policy = build_policy(cfg, pretrain=not cfg.run.resume)  # resume: the weights come from the checkpoint
    policy.to(device)
    critic = ValueHead.for_policy(policy, hidden_dim=128).to(device) if a.advantage == "gae" else None
    chain_actor = ChainActor(
        policy.actor, a.ft_steps, x0_clip=cfg.model.flow_x0_clip, explore_frozen=a.explore_frozen
    )
    rollout_policy = executed_prefix(policy.with_actor(chain_actor), cfg)
    greedy_policy = policy.with_actor(chain_actor.greedy())  # evaluate() executes its prefix
    loss = DenoisingPPOLoss(
        policy,
        critic,
        ft_steps=a.ft_steps,
        num_exec_steps=a.num_exec_steps,
        clip_epsilon=a.clip_epsilon,
        clip_epsilon_base=a.clip_epsilon_base,
        ratio_level=a.ratio_level,
        log_prob_reduction=a.log_prob_reduction,
        gamma_denoising=a.gamma_denoising,
        entropy_coeff=a.entropy_coeff,
        critic_coeff=a.critic_coeff,
        normalize_advantage=a.normalize_advantage,
        train_backbone=a.train_backbone,
        x0_clip=cfg.model.flow_x0_clip,
    )
    loss.to(device)  # its own buffers (clip coefficients); the policy and critic are there already
    actor_params = list(loss.actor_parameters())
    opt_actor = torch.optim.AdamW(
        actor_params, lr=t.actor_lr, weight_decay=t.weight_decay, fused=common.fused_adamw_ok(actor_params)
    )
    opt_critic = None
    if critic is not None:
        critic_params = list(loss.critic_parameters())
        opt_critic = torch.optim.AdamW(
            critic_params, lr=t.critic_lr, fused=common.fused_adamw_ok(critic_params)
        )
    gen = torch.Generator().manual_seed(cfg.run.seed)  # minibatch order; resume restores its state
    parts = dict(
        policy=policy,
        critic=critic,
        chain_actor=chain_actor,
        opt_actor=opt_actor,
        opt_critic=opt_critic,
        gen=gen,
    )
    it, history = (0, {})
    if cfg.run.resume:
        it, history = _resume(run_dir, cfg, parts, device)
    if "before" not in history:
        history["before"] = evaluate(cfg, greedy_policy)
        if cfg.eval.train_episodes:
            history["before_train"] = evaluate(
                cfg, greedy_policy, split="train", episodes=cfg.eval.train_episodes
            )
        metrics.log({f"eval/{k}": v for k, v in history["before"].items()}, it)

    gae = GAE(gamma=a.gamma, lmbda=a.lmbda, value_network=None)
    mc = None
    if a.advantage == "grpo":
        from torchrl.objectives.llm import MCAdvantage

        mc = MCAdvantage(a.grpo_size, prompt_key="group_id", trajectory_return="sum")
    t0 = time.time()
    collection = None
    if it < t.iterations:
        e = cfg.env
        collection = SeededCollection(
            functools.partial(make_collector, cfg, rollout_policy),
            cfg.run.seed,
            running_episodes=e.num_workers * (e.toy_envs if e.kind == "toy" else 1),
            # GRPO's groups span batches, so their episodes keep running; RayCollector has no reset
            seeded=a.advantage == "gae" and e.backend != "ray",
        )
    history.setdefault("faulted_episodes", 0)
    bar = tqdm(
        total=t.iterations, initial=it, desc="online_finetune", unit="it", disable=None
    )  # None: off without a TTY
    stopped_by = None
    try:
        with common.stop_on_signal("online_finetune") as stop:
            while collection is not None and it < t.iterations:
                batch, fault = collection.collect(it)
                batch = batch.to(device)
                stats = _rollout_stats(batch)
                stats["rollout/faulted_episodes"] = float(fault.episodes if fault else 0)
                if fault is not None:
                    history["faulted_episodes"] += fault.episodes
                    history.setdefault("faults", []).append(dataclasses.asdict(fault))
                add_values(batch, policy, critic)
                if not a.bootstrap_truncated:  # a time-out is a failure of the success-within-budget task
                    batch.set(("next", "terminated"), batch.get(("next", "done")).clone())
                data = None
                if mc is None:
                    gae(batch)
                    data = batch.reshape(-1)
                    stats["rollout/value_target_std"] = float(data.get("value_target").std())
                    stats["rollout/value_mean"] = float(data.get("state_value").mean())
                else:
                    data = group_advantage(batch, mc, step_key=DECISION_COUNT)
                if data is not None:
                    policy.train()
                    warm = it < t.critic_warmup
                    stats.update(
                        _update(loss, data, opt_actor, opt_critic, cfg, actor_step=not warm, generator=gen)
                    )
                collection.update_policy_weights_()  # push the new weights to the rollout workers
                it += 1
                stats["time/elapsed_s"] = time.time() - t0
                if cfg.eval.every and it % cfg.eval.every == 0 and it < t.iterations:
                    stats.update({f"eval/{k}": v for k, v in evaluate(cfg, greedy_policy).items()})
                metrics.log(stats, it)
                bar.update(1)
                bar.set_postfix(success=f"{stats['rollout/success']:.2f}")
                if log_fn is not None:
                    log_fn({"iteration": it, **stats})
                if t.save_every and it % t.save_every == 0 and it < t.iterations:
                    _checkpoint(run_dir, it, parts, cfg, history)
                if it < t.iterations and stop.requested:  # between two iterations: weights, optimizers
                    stopped_by = stop.signal_name  # and counter agree
                    break
            if stopped_by is None and stop.requested:  # during the last iteration
                stopped_by = stop.signal_name
    finally:
        bar.close()
        if collection is not None:
            collection.shutdown()
    if stopped_by is not None:
        path = _checkpoint(run_dir, it, parts, cfg, history)
        plot_metrics(run_dir)
        metrics.close()
        raise common.StopRequested(
            f"[online_finetune] stopped by {stopped_by} at iteration {it}/{t.iterations}; saved {path}; "
            f"resume with: python -m stemvla.recipes.online_finetune run.resume=true "
            f"run.run_name={run_dir.name} run.out_dir={cfg.run.out_dir}",
            stopped_by,
        )
    history["after"] = evaluate(cfg, greedy_policy)
    if cfg.eval.train_episodes:
        history["after_train"] = evaluate(cfg, greedy_policy, split="train", episodes=cfg.eval.train_episodes)
    metrics.log({f"eval/{k}": v for k, v in history["after"].items()}, it)
    path = _checkpoint(run_dir, it, parts, cfg, history)
    summary = {
        "run_dir": str(run_dir),
        "checkpoint": str(path),
        "iterations": it,
        "train_time_s": time.time() - t0,
    }
    summary.update(history)
    common.atomic_write_text(run_dir / "summary.json", json.dumps(summary, indent=2))
    plot_metrics(run_dir)
    metrics.close()  # an error instead ends the process, and wandb finishes its run at exit
    return summary


# --------------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------------
def parse_overrides(args: Sequence[str]) -> dict[str, Any]:
    """``["train.iterations=10", "--model.actor=flow"]`` -> ``{"train.iterations": "10", ...}`` (text;
    :func:`~stemvla.configs.rl.rl_config` types it by the fields).

    Example:
        >>> parse_overrides(["train.iterations=10", "--model.actor=flow"])
        {'train.iterations': '10', 'model.actor': 'flow'}
    """
    with cli.prefixed("online_finetune"):
        return cli.parse_command_line(args, RLConfig()).overrides


def parse_args(argv: Sequence[str]) -> RLConfig:
    """``[preset] [config=FILE] key=value ...`` -> :class:`RLConfig`, typed by the fields.

    Example:
        >>> parse_args(["quick", "train.iterations=2", "model.actor=flow"]).train.iterations
        2
        >>> parse_args(["quick", "train.iterations=ten"])
        Traceback (most recent call last):
        ...
        stemvla.configs.cli.ConfigError: online_finetune: train.iterations: expected an int, got 'ten'
    """
    with cli.prefixed("online_finetune"):
        line = cli.parse_command_line(argv, RLConfig(), presets=RL_PRESETS)
        cfg = rl_config(line.preset or "toy", **line.overrides)
        return resumed_config(cfg, line.overrides, preset=line.preset) if cfg.run.resume else cfg


def help_text(argv: Sequence[str]) -> str:
    """``--help``: the presets and every key, with the defaults of the preset ``argv`` names."""
    from stemvla.policy import model_config

    words = [a for a in argv if a not in cli.HELP_WORDS]
    preset = cli.parse_command_line(words, RLConfig(), presets=RL_PRESETS).preset or "toy"
    cfg = RL_PRESETS[preset]()
    return cli.format_help(
        usage=cli.usage(
            "online_finetune", "stemvla-finetune", "[preset] [config=FILE.json|.toml] [key=value ...]"
        ),
        description=cli.description(__doc__),
        keys=cli.config_keys(cfg),
        presets=RL_PRESETS,
        preset=preset,
        default="toy",
        sections=[
            (
                f"model.overrides.<field> entries (a fresh policy's fields, model preset {cfg.model.preset!r})",
                cli.config_keys(model_config(cfg.model.preset), "model.overrides."),
            )
        ],
    )


def resumed_config(cfg: RLConfig, overrides: dict[str, Any], *, preset: str | None = None) -> RLConfig:
    """``run.resume=true``: the config saved in the run's latest checkpoint with the command line's
    ``overrides`` on top (offline_bc's and LeRobot's convention); ``preset``, when named, must be the run's."""
    run_dir = resolve_run_dir(cfg)
    resumed = common.resumed_train_config(
        run_dir,
        lambda saved: rl_config(RLConfig.from_dict(saved), **overrides),
        preset=preset,
        recipe="online_finetune",
        run_name_key="run.run_name",
    )
    if resumed is None:
        return cfg
    resumed.run.resume, resumed.run.run_name, resumed.run.out_dir = True, run_dir.name, cfg.run.out_dir
    return resumed


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if cli.wants_help(argv):
        with cli.prefixed("online_finetune"):
            print(help_text(argv))
        return 0
    cfg = parse_args(argv)
    summary = train(cfg, log_fn=lambda row: print(json.dumps(row), flush=True))
    print(json.dumps({k: summary[k] for k in ("run_dir", "before", "after")}, indent=2), flush=True)
    return 0


def console_main() -> None:
    """The ``stemvla-finetune`` console script."""
    common.run_cli(main)


if __name__ == "__main__":
    console_main()
