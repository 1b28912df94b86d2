"""Offline behaviour cloning of a StemVLA policy, then evaluation in LIBERO.

``python -m stemvla.recipes.offline_bc [preset] [config=FILE] [key=value ...]`` (or ``stemvla-train``;
``--help`` lists the presets and every key) with no arguments runs the
embedded default: scripted demos of LIBERO-Object task 0 (generated once into
``~/.cache/stemvla/demos``), the ``small`` model trained on the CPU (AdamW, two parameter groups,
cosine with 5% warm-up, fp32), then the standard evaluation on the task's 50 fixed init
states. Presets and keys: :mod:`stemvla.configs.train` (``quick`` is a smoke run of minutes).

The run directory ``<out_dir>/<run_name>/`` gets ``checkpoints/step_<n>/`` (see
:mod:`stemvla.recipes.common` for the format; ``BEST``/``LATEST`` pointers), ``logs/scalars/*.csv``
(torchrl ``CSVLogger``; ``log.backend=wandb`` for W&B, offline unless logged in), ``loss.png``,
``success.png``, ``eval/results.{json,md}`` and ``eval/videos/*.mp4``.

``torchrun --nproc-per-node N -m stemvla.recipes.offline_bc ...`` trains with DDP (gloo on CPU, NCCL
on GPU); ``optim.batch_size`` is per process.

Example:
    >>> # python -m stemvla.recipes.offline_bc                      # the default run
    >>> # python -m stemvla.recipes.offline_bc quick                # smoke run, minutes
    >>> # python -m stemvla.recipes.offline_bc paper data.source=datasets/libero_90 device=cuda
    >>> # python -m stemvla.recipes.offline_bc run_name=my-run resume=true
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import math
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from tensordict import TensorDict
from torch import nn
from tqdm.auto import tqdm

from stemvla import keys, make_stemvla
from stemvla.configs import cli
from stemvla.configs.train import (
    PRESETS,
    ConfigError,
    TrainConfig,
    apply_overrides,
    check_train_config,
    geometry_coeff,
    model_keys,
    train_config,
)
from stemvla.data.augment import RandomShift
from stemvla.data.feature_cache import FeatureCache, precompute_frame_features
from stemvla.data.replay_buffer import make_replay_buffer, make_train_val_buffers
from stemvla.data.stats import load_or_compute_stats
from stemvla.modules.actors import FlowMatchingActor
from stemvla.objectives import StemVLALoss, default_action_loss, total_loss
from stemvla.recipes.common import (
    BEST,
    LATEST,
    RNG_FILE,
    TRAIN_WEIGHTS_FILE,
    DistInfo,
    RecipeError,
    StopRequested,
    atomic_write_text,
    autocast,
    barrier,
    capture_rng,
    check_compatible,
    close_distributed,
    code_version,
    configure_threads,
    fused_adamw_ok,
    init_distributed,
    load_state_file,
    load_training_state,
    load_weights,
    log_evaluation,
    make_logger,
    make_normalizers,
    make_run_dir,
    plot_curves,
    prune_checkpoints,
    read_checkpoint_config,
    read_pointer,
    read_scalars,
    report_config_changes,
    resolve_checkpoint,
    restore_rng,
    resume_run_name,
    resumed_train_config,
    run_cli,
    save_checkpoint,
    seed_everything,
    set_generator_state,
    set_pointer,
    set_rng_state,
    stop_on_signal,
    stop_requested_anywhere,
)
from stemvla.training.ema import WeightEMA

# Keys that name or steer the run rather than what it trains; resume does not report them as changed.
_RUN_KEYS = ("resume", "run_name", "out_dir", "threads", "device", "log.progress")

_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


# ------------------------------------------------------------------------------------------------ data
def demo_dir(cfg: TrainConfig, image_size: int) -> Path:
    """Where the generated demos of this config live (one directory per suite / count / image size)."""
    d = cfg.data
    suffix = "" if d.render_mode == "default" else f"-{d.render_mode}"
    suffix += f"-noise{d.action_noise:g}" if d.action_noise > 0 else ""
    suffix += f"-drop{d.drop_height:g}" if d.drop_height > 0 else ""
    return Path(d.cache_dir).expanduser() / "demos" / f"{d.suite}-n{d.num_demos}-{image_size}px{suffix}"


def generate_demos(cfg: TrainConfig, image_size: int, *, progress: bool = True) -> list[Path]:
    """Run ``stemvla.recipes.generate_demos`` (it skips finished tasks: a second run reuses the cache)."""
    from stemvla.envs.libero import task_names

    out = demo_dir(cfg, image_size)
    names = task_names(cfg.data.suite)
    files = [out / f"{names[t]}_demo.hdf5" for t in cfg.data.tasks]
    if all(f.is_file() for f in files):
        return files
    cmd = [
        sys.executable, "-m", "stemvla.recipes.generate_demos", "--suite", cfg.data.suite,
        "--tasks", *map(str, cfg.data.tasks), "--num-demos", str(cfg.data.num_demos),
        "--out", str(out), "--image-size", str(image_size), "--render-mode", cfg.data.render_mode,
        "--action-noise", str(cfg.data.action_noise), "--drop-height", str(cfg.data.drop_height),
    ]  # fmt: skip
    if not progress:
        cmd.append("--no-progress")
    print(f"[offline_bc] generating demos: {' '.join(cmd[1:])}", flush=True)
    done = subprocess.run(cmd, check=False)
    missing = [f for f in files if not f.is_file()]
    if done.returncode != 0 or missing:
        raise RecipeError(
            f"demo generation failed (exit {done.returncode}); missing {[str(m) for m in missing]}"
        )
    return files


def synthetic_source(cfg: TrainConfig, image_size: int, num_episodes: int = 10, length: int = 12) -> Any:
    """A small learnable frame table (no simulator): tests, DDP checks, benchmarks."""
    from stemvla.data.frames import Episode, FrameTable

    g = torch.Generator().manual_seed(cfg.seed)
    episodes = []
    for e in range(num_episodes):
        image = torch.randint(0, 256, (length, 3, image_size, image_size), generator=g, dtype=torch.uint8)
        level = image.float().mean(dim=(1, 2, 3)) / 127.5 - 1.0
        action = level[:, None] * torch.linspace(-1, 1, 7)[None, :]
        action[:, -1] = torch.where(level > 0, 1.0, -1.0)
        frames = TensorDict(
            {
                keys.IMAGE: image,
                keys.WRIST_IMAGE: image.flip(-1),
                keys.STATE: torch.randn(length, 8, generator=g),
                keys.ACTION: action,
            },
            [length],
        )
        episodes.append(Episode(frames, f"synthetic task {e % 2}", f"synthetic:{e}"))
    return FrameTable.from_episodes(episodes)


def resolve_source(cfg: TrainConfig, info: DistInfo, image_size: int) -> Any:
    """``data.source`` -> something :func:`~stemvla.data.store.build_frame_store` reads (one-line errors)."""
    source = cfg.data.source
    if source == "generated":
        if info.is_main:
            generate_demos(cfg, image_size, progress=cfg.log.progress)
        barrier(info)
        from stemvla.data.libero_hdf5 import LiberoHDF5Dataset
        from stemvla.envs.libero import task_names

        names = task_names(cfg.data.suite)
        return LiberoHDF5Dataset(
            [demo_dir(cfg, image_size) / f"{names[t]}_demo.hdf5" for t in cfg.data.tasks]
        )
    if source == "synthetic":
        return synthetic_source(cfg, image_size)
    if source.startswith("lerobot:"):
        from stemvla.data.lerobot import LeRobotV3Dataset, is_lerobot_v3, load_lerobot, parse_key_map

        target = source.removeprefix("lerobot:")
        path = Path(target).expanduser()
        if target.startswith(("/", ".", "~")) and not path.exists():
            raise RecipeError(
                f"data.source={source!r}: {path} does not exist (a LeRobot v3 dataset directory or a "
                f"torchrl LeRobot memmap dataset)"
            )
        key_map = parse_key_map(cfg.data.lerobot_key_map)
        if is_lerobot_v3(path):  # the released layout: parquet + MP4, decoded here
            return LeRobotV3Dataset(path, key_map=key_map)
        try:
            if path.exists():  # <root>/<repo_id with '/' -> '_'>, torchrl's LeRobot cache layout
                return load_lerobot(path.name, root=path.parent, key_map=key_map)
            return load_lerobot(target, key_map=key_map)  # a repo id already in torchrl's cache (no download)
        except Exception as exc:  # torchrl raises many types for a bad dataset
            first = " ".join(str(exc).split())[:300]
            raise RecipeError(f"data.source={source!r}: cannot open the LeRobot dataset: {first}") from exc
    path = Path(source).expanduser()
    if not path.exists():
        raise RecipeError(
            f"data.source: {path} does not exist (give a file or directory of LIBERO HDF5 files, "
            f"'generated', 'synthetic' or 'lerobot:<path>')"
        )
    return path


def _feature_encoder(policy: nn.Module) -> nn.Module | None:
    """The frozen per-frame geometry encoder (shared by the history encoder and the FSGWP targets)."""
    if policy.geometry_encoder is not None:
        return policy.geometry_encoder
    for block in policy.encoder.module:
        enc = getattr(block, "feature_encoder", None)
        if enc is not None:
            return enc
    return None


class _AmpEncoder(nn.Module):
    """Runs a frozen frame encoder under bf16 autocast (its weights are this module's state dict)."""

    def __init__(self, encoder: nn.Module, amp: bool) -> None:
        super().__init__()
        self.encoder, self.amp = encoder, amp

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        with torch.no_grad(), autocast(frames.device, self.amp):
            return self.encoder(frames).float()


def frame_features(
    cfg: TrainConfig, policy: nn.Module, store: Any, *, progress: bool = False
) -> FeatureCache | None:
    """The frozen encoder's features of every frame of ``store``, cached on disk (``None`` when the
    run does not cache them or the policy has no frozen frame encoder).

    The cache key covers the frames, the encoder's weights and config and ``amp``, so the recipe and
    a later script (``bench/action_error.py``) given the same config share one cache.
    """
    encoder = _feature_encoder(policy)
    if not cfg.data.cache_features or encoder is None:
        return None
    cache_root = Path(cfg.data.cache_dir).expanduser() / "features"
    config = {"model": policy.config.to_dict()["geometry"], "amp": cfg.amp}
    return precompute_frame_features(
        store,
        _AmpEncoder(encoder, cfg.amp),
        cache_root,
        dtype=_DTYPES[cfg.data.feature_dtype],
        config=config,
        batch_size=16,
        progress=progress,
    )


def _feature_kwargs(features: FeatureCache | None) -> dict[str, Any]:
    return dict(features=features, feature_dtype=torch.float32) if features is not None else {}


def make_validation_buffer(
    cfg: TrainConfig, store: Any, episodes: Any, *, features: FeatureCache | None, **buffers_kwargs: Any
) -> Any:
    """The validation episodes' buffer: drawn without replacement from a fixed seed (``cfg.seed + 7``),
    so the recipe's validation loss and ``bench/action_error.py`` see the same batches of a run.

    ``buffers_kwargs`` are ``batch_size``, ``history`` and ``chunk``, as for ``make_replay_buffer``.
    """
    return make_replay_buffer(
        store,
        episodes=episodes,
        seed=cfg.seed + 7,
        replacement=False,
        **buffers_kwargs,
        **_feature_kwargs(features),
    )


# ------------------------------------------------------------------------------------------------ optim
def make_optimizer(policy: nn.Module, cfg: TrainConfig) -> torch.optim.Optimizer:
    """AdamW with two groups: backbone + trainable encoders + foresight heads (``lr``), action head (``head_lr``)."""
    head = {id(p) for p in policy.actor.parameters()}
    trainable = [p for p in policy.parameters() if p.requires_grad]
    groups = [
        {"params": [p for p in trainable if id(p) not in head], "lr": cfg.optim.lr, "name": "backbone"},
        {"params": [p for p in trainable if id(p) in head], "lr": cfg.optim.head_lr, "name": "action_head"},
    ]
    return torch.optim.AdamW(
        groups, betas=cfg.optim.betas, weight_decay=cfg.optim.weight_decay, fused=fused_adamw_ok(trainable)
    )


def make_scheduler(optimizer: torch.optim.Optimizer, total_steps: int, cfg: TrainConfig) -> Any:
    """Linear warm-up over ``warmup_fraction`` of the steps, then cosine to ``min_lr_fraction``."""
    warm = max(1, int(round(cfg.optim.warmup_fraction * total_steps)))
    floor = cfg.optim.min_lr_fraction

    def factor(step: int) -> float:
        if step < warm:
            return (step + 1) / warm
        progress = min(1.0, (step - warm) / max(1, total_steps - warm))
        return floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * progress))

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


class TrainStep(nn.Module):
    """``loss_module(batch)`` -> (total loss, detached loss TensorDict): the module DDP wraps."""

    def __init__(self, loss_module: StemVLALoss) -> None:
        super().__init__()
        self.loss_module = loss_module

    def forward(self, batch: TensorDict) -> tuple[torch.Tensor, TensorDict]:
        losses = self.loss_module(batch)
        return total_loss(losses), losses.detach()


# ------------------------------------------------------------------------------------------------ run
def resolve_run_dir(cfg: TrainConfig, info: DistInfo) -> Path:
    """The run directory; with ``resume=true`` the named run, else the newest one with a checkpoint."""
    name = resume_run_name(cfg.out_dir, cfg.run_name) if cfg.resume else cfg.run_name
    if not name:
        name = f"{cfg.preset}-{cfg.model}-{cfg.actor}-{time.strftime('%Y%m%d-%H%M%S')}"
    if info.distributed:
        box = [name]
        dist.broadcast_object_list(box, src=0)
        name = box[0]
    return make_run_dir(cfg.out_dir, name)


def build_policy(cfg: TrainConfig) -> nn.Module:
    seed_everything(cfg.seed)  # every rank builds identical weights (incl. the frozen geometry encoder)
    try:
        return make_stemvla(cfg.model, actor=cfg.actor, **cfg.model_overrides)
    except (KeyError, ValueError) as exc:
        raise ConfigError(" ".join(str(exc).strip("'\"").split())) from exc


def make_loss_module(policy: nn.Module, cfg: TrainConfig) -> StemVLALoss:
    """The training objective of ``cfg.optim``: loss weights, noise draws, the flow time distribution.

    Example:
        >>> from stemvla.configs.train import train_config
        >>> cfg = train_config("quick", actor="flow", **{"optim.flow_time": "beta"})
        >>> make_loss_module(build_policy(cfg), cfg).action_loss.time_sampling
        'beta'
    """
    # only what differs from the losses' defaults: a custom actor's make_loss need not take these
    kwargs: dict[str, Any] = {}
    if cfg.optim.noise_draws != 1:
        kwargs["repeated_diffusion_steps"] = cfg.optim.noise_draws
    if cfg.optim.flow_time != "uniform":
        if not isinstance(policy.actor, FlowMatchingActor):
            raise ConfigError(
                f"optim.flow_time={cfg.optim.flow_time!r} applies to the flow actor only; this run's "
                f"actor is {type(policy.actor).__name__} (set actor=flow or drop optim.flow_time)"
            )
        kwargs["time_sampling"] = cfg.optim.flow_time
    try:
        action_loss = default_action_loss(policy.actor, **kwargs)
    except ValueError as exc:
        raise ConfigError(f"optim (noise_draws / flow_time): {exc}") from exc
    return StemVLALoss(
        policy,
        action_loss,
        action_coeff=cfg.optim.action_coeff,
        geometry_coeff=geometry_coeff(cfg),
        image_coeff=cfg.optim.image_coeff,
    )


def evaluate_batches(
    step_fn: TrainStep, buffer: Any, num_batches: int, device: torch.device, amp: bool
) -> dict:
    """Mean losses over ``num_batches`` validation batches with a fixed noise seed (comparable over time)."""
    totals: dict[str, float] = {}
    step_fn.eval()
    with torch.random.fork_rng(devices=[]), torch.no_grad():
        torch.manual_seed(12345)
        for _ in range(num_batches):
            batch = buffer.sample().to(device)
            with autocast(device, amp):
                loss, losses = step_fn(batch)
            totals["loss"] = totals.get("loss", 0.0) + float(loss)
            for k, v in losses.items():
                if isinstance(k, str) and k.startswith("loss_"):
                    totals[k] = totals.get(k, 0.0) + float(v)
    step_fn.train()
    return {k: v / max(num_batches, 1) for k, v in totals.items()}


def train(cfg: TrainConfig, info: DistInfo) -> dict[str, Any]:
    """The whole recipe; returns ``{"run_dir", "checkpoint", "step", "val", "eval"}``."""
    t_start = time.time()
    check_train_config(cfg)  # before the run directory fills: a bad value is one line, now
    if cfg.final_eval or cfg.sim_eval_every > 0:
        from stemvla.recipes.evaluate import check_protocol, check_suite_tasks

        check_protocol(cfg.eval)
        check_suite_tasks(cfg.eval.suite, cfg.eval.tasks)
    if cfg.data.source == "generated":
        from stemvla.recipes.evaluate import check_suite_tasks

        check_suite_tasks(cfg.data.suite, cfg.data.tasks, key="data.suite", tasks_key="data.tasks")
    # the run's config.json and checkpoints record the FSGWP weight it trains with, not None
    cfg = dataclasses.replace(cfg, optim=dataclasses.replace(cfg.optim, geometry_coeff=geometry_coeff(cfg)))
    code = code_version()  # now, not when training ends: the checkout may change during a long run
    run_dir = resolve_run_dir(cfg, info)
    device = info.device
    policy = build_policy(cfg)
    image_size = policy.config.camera_size
    source = resolve_source(cfg, info, image_size)

    # data: one store, episode split, stats from the training episodes
    buffers_kwargs = dict(
        batch_size=cfg.optim.batch_size, history=policy.config.history_len, chunk=policy.config.chunk_size
    )
    split = make_train_val_buffers(
        source, val_fraction=cfg.data.val_fraction, seed=cfg.seed, **buffers_kwargs
    )
    store = split.store
    stats = load_or_compute_stats(
        store, store.root / f"stats-rank{info.rank}.json", episodes=split.split.train
    )
    policy.set_normalizers(*make_normalizers(stats, action_mode=cfg.data.action_norm))

    features = None
    if info.is_main:  # rank 0 writes the cache, the others read it
        features = frame_features(cfg, policy, store, progress=cfg.log.progress)
    barrier(info)
    if not info.is_main:
        features = frame_features(cfg, policy, store, progress=False)
    feature_kwargs = _feature_kwargs(features)
    t_prepared = time.time()  # demos, frame store, statistics and feature cache are ready
    # after the demo generation and feature precompute, so "auto" sees the cores free for training
    configure_threads(cfg.threads, world_size=info.world_size)
    augment = (
        RandomShift(cfg.data.image_shift, seed=cfg.seed * 1000 + info.rank)
        if cfg.data.image_shift > 0
        else None
    )
    train_rb = make_replay_buffer(
        store,
        episodes=split.split.train,
        seed=cfg.seed * 1000 + info.rank,
        augment=augment,
        **buffers_kwargs,
        **feature_kwargs,
    )
    val_rb = (
        make_validation_buffer(cfg, store, split.split.val, features=features, **buffers_kwargs)
        if len(split.split.val)
        else None
    )
    # every stream the loop draws from besides the global ones, saved with each checkpoint
    streams: dict[str, Any] = {"sampler": train_rb.sampler.generator}
    if augment is not None:
        streams["augment"] = augment.generator
    if val_rb is not None:
        streams["val_sampler"] = val_rb.sampler
    num_train_frames = int(store.frame_indices(split.split.train).numel())
    steps_per_epoch = max(1, math.ceil(num_train_frames / (cfg.optim.batch_size * info.world_size)))
    total_steps = cfg.optim.max_steps if cfg.optim.max_steps > 0 else int(cfg.optim.epochs * steps_per_epoch)
    if total_steps < 1:
        raise ConfigError("nothing to train: set optim.max_steps > 0 or optim.epochs > 0")

    if cfg.init_from:
        _init_from(policy, cfg.init_from)
    policy.to(device)
    if cfg.compile:
        policy.compile_nets()  # in place, same state-dict keys; final_eval loads an eager copy
    loss_module = make_loss_module(policy, cfg).to(device)
    optimizer = make_optimizer(policy, cfg)
    scheduler = make_scheduler(optimizer, total_steps, cfg)
    ema = WeightEMA(policy, cfg.optim.ema_decay) if cfg.optim.ema_decay > 0 else None
    step, best = 0, None
    if cfg.resume:
        step, best = _resume(run_dir, cfg, policy, optimizer, scheduler, streams, ema)

    def averaged() -> Any:
        """Evaluate / checkpoint with the EMA weights when the run keeps them."""
        return ema.swapped_in(policy) if ema is not None else contextlib.nullcontext()

    step_fn: nn.Module = TrainStep(loss_module)
    if info.distributed:
        step_fn = nn.parallel.DistributedDataParallel(
            step_fn, device_ids=[device.index] if device.type == "cuda" else None
        )

    logger = make_logger(cfg.log, run_dir, config=cfg) if info.is_main else None
    if info.is_main:
        atomic_write_text(
            run_dir / "config.json",
            json.dumps({"train": cfg.to_dict(), "model": policy.config.to_dict()}, indent=1),
        )
        counts = policy.parameter_counts()
        trainable = sum(t for t, _ in counts.values())
        print(
            f"[offline_bc] run {run_dir} | {cfg.model}/{cfg.actor} {trainable / 1e6:.2f}M trainable | "
            f"{store.num_episodes} episodes ({len(split.split.train)} train), {num_train_frames} train frames | "
            f"{total_steps} steps x {cfg.optim.batch_size} x {info.world_size} | device {device} amp={cfg.amp} "
            f"threads={torch.get_num_threads()}",
            flush=True,
        )

    def checkpoint(at_step: int, val: dict | None) -> Path:
        state = {
            "step": at_step,
            "epoch": at_step / steps_per_epoch,
            "total_steps": total_steps,
            "val": val,
            "best": best,
            "world_size": info.world_size,
            "device": str(device),  # what eval.device=auto evaluates on (common.trained_device)
        }
        extra = None
        if ema is not None:
            state["ema_updates"] = ema.num_updates
            extra = {
                TRAIN_WEIGHTS_FILE: {
                    n: p.detach().clone() for n, p in policy.named_parameters() if n in ema.shadow
                }
            }
        with averaged():
            path = save_checkpoint(
                run_dir / "checkpoints" / f"step_{at_step:07d}",
                policy,
                train_config=cfg,
                stats=stats,
                optimizer=optimizer,
                scheduler=scheduler,
                trainer_state=state,
                extra_tensors=extra,
                extra_files={RNG_FILE: functools.partial(torch.save, capture_rng(streams))},
            )
        set_pointer(run_dir, LATEST, path, step=at_step)
        return path

    val_metrics: dict | None = None
    bar = tqdm(
        total=total_steps,
        initial=step,
        desc="train",
        unit="step",
        disable=not (cfg.log.progress and info.is_main),
    )
    t_window, n_window = time.time(), 0
    step_fn.train()
    stopped_by = None
    try:
        with stop_on_signal("offline_bc") as stop:
            while step < total_steps:
                if stop_requested_anywhere(stop, info):  # between two steps: weights, optimizer,
                    stopped_by = stop.signal_name or "a signal on another rank"  # schedule and step agree
                    break
                batch = train_rb.sample().to(device)
                with autocast(device, cfg.amp):
                    loss, losses = step_fn(batch)
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                grad_norm = nn.utils.clip_grad_norm_(policy.parameters(), cfg.optim.grad_clip)
                optimizer.step()
                scheduler.step()
                if ema is not None:
                    ema.update(policy)
                step += 1
                n_window += batch.shape[0] * info.world_size
                bar.update(1)
                if logger is not None and (step % cfg.log.log_every == 0 or step == total_steps):
                    rate = n_window / max(time.time() - t_window, 1e-9)
                    t_window, n_window = time.time(), 0
                    logger.log_scalar("train_loss", loss.item(), step=step)
                    for k, v in losses.items():
                        if isinstance(k, str) and k.startswith("loss_"):
                            logger.log_scalar(f"train_{k}", float(v), step=step)
                    logger.log_scalar("train_grad_norm", float(grad_norm), step=step)
                    logger.log_scalar("train_lr", scheduler.get_last_lr()[0], step=step)
                    logger.log_scalar("train_samples_per_s", rate, step=step)
                    bar.set_postfix(loss=f"{loss.item():.4f}", sps=f"{rate:.1f}")
                at_val = cfg.val_every > 0 and step % cfg.val_every == 0
                at_ckpt = cfg.checkpoint_every > 0 and step % cfg.checkpoint_every == 0
                if (at_val or step == total_steps) and val_rb is not None:
                    with averaged():
                        val_metrics = evaluate_batches(step_fn, val_rb, cfg.val_batches, device, cfg.amp)
                    if logger is not None:
                        for k, v in val_metrics.items():
                            logger.log_scalar(f"val_{k}", v, step=step)
                sim = None
                if (
                    info.is_main
                    and cfg.sim_eval_every > 0
                    and step % cfg.sim_eval_every == 0
                    and step < total_steps
                ):
                    with averaged():
                        sim = _periodic_eval(policy, cfg, run_dir, step, logger)
                if info.is_main and (at_ckpt or at_val or sim is not None or step == total_steps):
                    path = checkpoint(step, val_metrics)
                    best = _update_best(run_dir, path, step, best, cfg, val_metrics, sim)
                    prune_checkpoints(run_dir, keep=2)
                barrier(info) if (at_ckpt or at_val) else None
            if stopped_by is None and stop_requested_anywhere(stop, info):  # during the last step
                stopped_by = stop.signal_name or "a signal on another rank"
    finally:
        bar.close()
    if stopped_by is not None:
        saved = None
        latest = read_pointer(run_dir, LATEST)
        if latest is not None and latest.get("step") == step:  # this step's checkpoint is written
            saved = run_dir / "checkpoints" / latest["checkpoint"]
        elif info.is_main and step > 0:
            saved = checkpoint(step, val_metrics)
        barrier(info)
        where = f"saved {saved}" if saved is not None else "nothing to save (no step done)"
        raise StopRequested(
            f"[offline_bc] stopped by {stopped_by} at step {step}/{total_steps}; {where}; resume with: "
            f"python -m stemvla.recipes.offline_bc resume=true run_name={run_dir.name} out_dir={cfg.out_dir}",
            stopped_by if stopped_by.startswith("SIG") else "SIGTERM",
        )
    result: dict[str, Any] = {
        "run_dir": str(run_dir),
        "step": step,
        "val": val_metrics,
        "prepare_time_s": round(t_prepared - t_start, 1),  # demos (when generated), stats, features
        "train_time_s": round(time.time() - t_prepared, 1),  # the training loop and its evaluations
        "data": {  # what was trained on: runs with the same fingerprint saw the same frames
            "fingerprint": store.fingerprint,
            "episodes": store.num_episodes,
            "train_episodes": len(split.split.train),
            "train_frames": num_train_frames,
        },
        "code": code,
    }
    if info.distributed:
        result["ddp"] = _check_ranks_agree(policy, run_dir, info)
    if not info.is_main:
        return result
    best_ckpt = resolve_checkpoint(run_dir, prefer=BEST)
    result["checkpoint"] = str(best_ckpt)
    if cfg.final_eval:
        result["eval"] = final_eval(cfg, run_dir, best_ckpt, step, logger)
    _plots(run_dir, result.get("eval"))
    result["wall_time_s"] = round(time.time() - t_start, 1)
    # atomic: bench/ablation.py takes an existing summary.json as "this variant is done"
    atomic_write_text(run_dir / "summary.json", json.dumps(_jsonable(result), indent=1))
    print(f"[offline_bc] done in {result['wall_time_s'] / 60:.1f} min; run directory {run_dir}")
    return result


def _jsonable(result: dict) -> dict:
    out = dict(result)
    if isinstance(out.get("eval"), dict):
        out["eval"] = {k: v for k, v in out["eval"].items() if k != "episodes_detail"}
    return out


def _init_from(policy: nn.Module, path: str) -> None:
    """Load weights (not the normalizers: this run's data statistics are kept) from another checkpoint."""
    from safetensors.torch import load_file

    ckpt = resolve_checkpoint(path)
    check_compatible(ckpt, read_checkpoint_config(ckpt)["model"], policy.config.to_dict())
    state = load_file(str(ckpt / "model.safetensors"))
    state = {k: v for k, v in state.items() if "_normalizer." not in k}
    missing, unexpected = policy.load_state_dict(state, strict=False)
    loaded = {_storage(v) for k, v in policy.state_dict().items() if k in state}
    missing = [
        k for k in missing if "_normalizer." not in k and _storage(policy.state_dict()[k]) not in loaded
    ]
    if missing or unexpected:
        raise RecipeError(
            f"init_from={path}: weights do not match (missing {missing[:3]}, unexpected {unexpected[:3]})"
        )
    print(f"[offline_bc] initialised from {ckpt}")


def _storage(t: torch.Tensor) -> int:
    """safetensors stores a tensor shared by two modules once: aliases share this storage pointer."""
    return t.untyped_storage().data_ptr()


def _resume(
    run_dir: Path,
    cfg: TrainConfig,
    policy: nn.Module,
    optimizer: Any,
    scheduler: Any,
    streams: dict[str, Any],
    ema: WeightEMA | None,
) -> tuple[int, Any]:
    from safetensors.torch import load_file

    ckpt = resolve_checkpoint(run_dir, prefer=LATEST)
    saved = read_checkpoint_config(ckpt)
    check_compatible(ckpt, saved["model"], policy.config.to_dict())
    report_config_changes("offline_bc", ckpt, saved.get("train"), cfg.to_dict(), ignore=_RUN_KEYS)
    load_weights(policy, ckpt / "model.safetensors")
    state = load_training_state(ckpt, optimizer, scheduler)
    raw_file = ckpt / TRAIN_WEIGHTS_FILE
    if ema is not None:
        if not raw_file.is_file():
            raise RecipeError(
                f"resume: {ckpt} has no {TRAIN_WEIGHTS_FILE} (saved without EMA); resume with optim.ema_decay=0"
            )
        ema.load_state_dict(dict(policy.named_parameters()), state.get("ema_updates", 0))
    if raw_file.is_file():  # model.safetensors holds the EMA: the optimizer continues from its own weights
        raw = load_file(str(raw_file))
        with torch.no_grad():
            for name, param in policy.named_parameters():
                if name in raw:
                    param.copy_(raw[name])
    if (ckpt / RNG_FILE).is_file():
        missing = restore_rng(load_state_file(ckpt / RNG_FILE), streams)
        if missing:
            print(
                f"[offline_bc] resume: {ckpt / RNG_FILE} has no {missing} state; they restart from their seeds"
            )
    else:  # written before RNG_FILE: the CPU generators only
        if "rng" in state:
            set_rng_state(state["rng"])
        if "sampler" in state:
            set_generator_state(streams["sampler"], state["sampler"])
    print(f"[offline_bc] resumed from {ckpt} at step {state.get('step', 0)}")
    return int(state.get("step", 0)), state.get("best")


def _update_best(
    run_dir: Path, path: Path, step: int, best: Any, cfg: TrainConfig, val: dict | None, sim: dict | None
) -> Any:
    """Point BEST at ``path`` if it improves the selection metric (success, then -val loss; or newest)."""
    if cfg.select_by == "last":
        score = [0.0, float(step)]
    elif cfg.select_by == "success" and sim is not None:
        score = [sim["success_rate"], -(val or {}).get("loss", 0.0)]
    elif val is not None:
        score = [-1.0, -val["loss"]] if cfg.select_by == "success" else [0.0, -val["loss"]]
    else:
        score = [-1.0, float(step)]  # no validation data: the newest checkpoint
    if best is None or score >= best["score"]:
        best = {"score": score, "checkpoint": path.name, "step": step}
        set_pointer(run_dir, BEST, path, step=step, score=score, select_by=cfg.select_by)
    return best


def _periodic_eval(policy: nn.Module, cfg: TrainConfig, run_dir: Path, step: int, logger: Any) -> dict:
    """Simulator evaluation on held-out init states (the last ``sim_eval_episodes`` of the 50)."""
    from stemvla.recipes.evaluate import evaluate_policy

    ecfg = dataclasses.replace(
        cfg.eval,
        num_episodes=cfg.sim_eval_episodes,
        init_state_offset=50 - cfg.sim_eval_episodes,
        num_videos=0,
    )
    summary = evaluate_policy(
        policy, ecfg, out_dir=run_dir / "periodic_eval" / f"step_{step:07d}", progress=False
    )
    policy.train()
    if logger is not None:
        logger.log_scalar("eval_success_rate", summary["success_rate"], step=step)
    return summary


def final_eval(cfg: TrainConfig, run_dir: Path, ckpt: Path, step: int, logger: Any) -> dict[str, Any]:
    """Evaluate the selected checkpoint with ``cfg.eval``; prints and writes the success table."""
    from stemvla.recipes.common import load_policy, resolve_eval_device, trained_device
    from stemvla.recipes.evaluate import evaluate_policy, markdown_table

    device = resolve_eval_device(cfg.eval.device, trained_device(ckpt))
    policy = load_policy(ckpt, device=device)
    print(
        f"[offline_bc] evaluating {ckpt.name} in LIBERO ({cfg.eval.num_episodes} episodes per task, "
        f"policy on {device})",
        flush=True,
    )
    summary = evaluate_policy(
        policy, cfg.eval, out_dir=run_dir / "eval", progress=cfg.log.progress, checkpoint=str(ckpt)
    )
    log_evaluation(logger, summary, step, video_dir=run_dir / "eval" / "videos")
    print(markdown_table(summary), flush=True)
    return summary


def _plots(run_dir: Path, summary: dict | None) -> None:
    scalars = read_scalars(run_dir)
    losses = {k: v for k, v in scalars.items() if k.startswith(("train_loss", "val_loss"))}
    plot_curves(losses, run_dir / "loss.png", title="StemVLA offline BC", ylabel="loss", logy=True)
    success = {k: v for k, v in scalars.items() if k == "eval_success_rate"}
    if summary is not None:
        _success_bars(summary, run_dir / "success.png")
    elif success:
        plot_curves(success, run_dir / "success.png", title="LIBERO success", ylabel="success rate")


def _success_bars(summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [f"task {t}" for t in summary["tasks"]] + ["all"]
    rates = [t["success_rate"] for t in summary["tasks"].values()] + [summary["success_rate"]]
    cis = [t["ci95"] for t in summary["tasks"].values()] + [summary["ci95"]]
    err = [[r - lo for r, (lo, _) in zip(rates, cis)], [hi - r for r, (_, hi) in zip(rates, cis)]]
    fig, ax = plt.subplots(figsize=(max(4, 1.2 * len(names)), 3.5))
    ax.bar(names, rates, yerr=err, capsize=4, color="tab:green")
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate (95% CI)")
    ax.set_title(f"{summary['suite']}, replan every {summary['protocol']['replan_every']}")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _check_ranks_agree(policy: nn.Module, run_dir: Path, info: DistInfo) -> dict[str, Any]:
    """All-gather a parameter checksum; rank 0 writes ``ddp_check.json`` (DDP keeps replicas identical)."""
    flat = torch.cat([p.detach().float().reshape(-1) for p in policy.parameters()]).cpu()
    mine = [float(flat.sum()), float(flat.abs().sum()), float((flat * torch.arange(flat.numel()) % 7).sum())]
    gathered: list[Any] = [None] * info.world_size
    dist.all_gather_object(gathered, mine)
    agree = all(g == gathered[0] for g in gathered)
    report = {"world_size": info.world_size, "checksums": gathered, "agree": agree}
    if info.is_main:
        atomic_write_text(run_dir / "ddp_check.json", json.dumps(report, indent=1))
    return report


# ------------------------------------------------------------------------------------------------ CLI
def parse_cli(argv: list[str]) -> TrainConfig:
    """``[preset] [config=FILE] key=value ...`` -> :class:`TrainConfig` (``preset=quick`` works too).

    With ``resume=true`` the run's own config (see :func:`resumed_config`) is the base instead of
    the preset.

    Example:
        >>> parse_cli(["quick", "seed=3"]).seed
        3
        >>> parse_cli(["quick", "optim.max_steps=ten"])
        Traceback (most recent call last):
        ...
        stemvla.configs.cli.ConfigError: offline_bc: optim.max_steps: expected an int, got 'ten'
    """
    with cli.prefixed("offline_bc"):
        line = cli.parse_command_line(argv, TrainConfig(), presets=PRESETS)
        cfg = train_config(line.preset or "default", **line.overrides)
        return resumed_config(cfg, line.overrides, preset=line.preset) if cfg.resume else cfg


def help_text(argv: list[str]) -> str:
    """``--help``: the presets and every key, with the defaults of the preset ``argv`` names."""
    line = cli.parse_command_line(
        [a for a in argv if a not in cli.HELP_WORDS], TrainConfig(), presets=PRESETS
    )
    preset = line.preset or "default"
    cfg = PRESETS[preset]()
    model = model_keys(cfg.model, cfg.model_overrides)
    return cli.format_help(
        usage=cli.usage("offline_bc", "stemvla-train", "[preset] [config=FILE.json|.toml] [key=value ...]"),
        description=cli.description(__doc__),
        keys=[k for k in cli.config_keys(cfg) if k.name != "model_overrides"],
        presets=PRESETS,
        preset=preset,
        default="default",
        sections=[(f"model keys (fields of model preset {cfg.model!r}; docs/presets.md)", model)],
    )


def resumed_config(cfg: TrainConfig, overrides: dict[str, Any], *, preset: str | None = None) -> TrainConfig:
    """The config ``resume=true`` continues with: the one saved in the run's latest checkpoint, with
    the command line's ``overrides`` applied on top (as LeRobot's ``--resume`` does).

    So ``resume=true run_name=<run>`` alone continues the run as it was started, whatever the
    defaults of the code are now (an FSGWP weight, a step count), and ``optim.max_steps=6000``
    added to it extends the run. A checkpoint without a ``train`` section (saved from user code)
    leaves ``cfg`` as the command line made it. ``preset``, when the command line names one, must
    be the run's.
    """
    name = resume_run_name(cfg.out_dir, cfg.run_name)
    resumed = resumed_train_config(
        Path(cfg.out_dir).expanduser() / name,
        lambda saved: apply_overrides(TrainConfig.from_dict(saved), overrides),
        preset=preset,
        recipe="offline_bc",
    )
    if resumed is None:
        return cfg
    resumed.resume, resumed.run_name, resumed.out_dir = True, name, cfg.out_dir
    return resumed


def main(argv: list[str]) -> int:
    if cli.wants_help(argv):
        with cli.prefixed("offline_bc"):
            print(help_text(argv))
        return 0
    cfg = parse_cli(argv)
    info = init_distributed(cfg.device)
    try:
        train(cfg, info)
    finally:
        close_distributed(info)
    return 0


def console_main() -> None:
    """The ``stemvla-train`` console script."""
    run_cli(main)


if __name__ == "__main__":
    console_main()
