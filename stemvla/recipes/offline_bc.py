"""Offline behaviour cloning of a StemVLA policy, then evaluation in LIBERO.

``python -m stemvla.recipes.offline_bc [preset] [config=FILE] [key=value ...]`` (or ``stemvla-train``;
``--help`` lists the presets and every key) with no arguments runs the
embedded default: scripted demos of LIBERO-Object task 0 (generated once into
``~/.cache/stemvla/demos``), the ``small`` model trained on the CPU (AdamW, two parameter groups,
cosine with 5% warm-up, fp32), then the standard evaluation on the task's 50 fixed init
states. Presets and keys: :mod:`stemvla.configs.train` (``quick`` is a smoke run of minutes).

The run directory ``<out_dir>/<run_name>/`` gets ``checkpoints/step_<n>/`` (see
:mod:`stemvla.training` for the format; ``BEST``/``LATEST`` pointers), ``logs/scalars/*.csv``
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

import dataclasses
import time
from pathlib import Path
from typing import Any

import torch
from torch import nn
from tqdm.auto import tqdm

from stemvla.configs import cli
from stemvla.configs.train import (
    PRESETS,
    TrainConfig,
    check_train_config,
    geometry_coeff,
    model_keys,
    train_config,
)
from stemvla.training import (
    BEST,
    DistInfo,
    StopRequested,
    autocast,
    barrier,
    close_distributed,
    code_version,
    configure_threads,
    init_distributed,
    log_evaluation,
    make_logger,
    prune_checkpoints,
    resolve_checkpoint,
    run_cli,
    stop_on_signal,
    stop_requested_anywhere,
)
from stemvla.training.bc_data import count_steps, make_bc_buffers, prepare_data, resolve_source
from stemvla.training.bc_run_dir import resolve_run_dir, write_run_config, write_summary
from stemvla.training.bc_state import (
    BCCheckpointer,
    check_ranks_agree,
    ema_weights,
    init_weights_from,
    restore_training,
    resumed_config,
    update_best,
)
from stemvla.training.bc_step import TrainStep, build_policy, distributed, evaluate_batches, make_loss_module
from stemvla.training.ema import WeightEMA
from stemvla.training.optim import make_optimizer, make_scheduler
from stemvla.training.plots import plot_run
from stemvla.training.train_log import SampleRate, log_train_step


# ------------------------------------------------------------------------------------------------ config
def checked_config(cfg: TrainConfig) -> TrainConfig:
    """Refuse a bad value in one line before the run directory fills; fix the FSGWP weight to a number."""
    check_train_config(cfg)
    if cfg.final_eval or cfg.sim_eval_every > 0:
        from stemvla.evaluation import check_protocol, check_suite_tasks

        check_protocol(cfg.eval)
        check_suite_tasks(cfg.eval.suite, cfg.eval.tasks)
    if cfg.data.source == "generated":
        from stemvla.evaluation import check_suite_tasks

        check_suite_tasks(cfg.data.suite, cfg.data.tasks, key="data.suite", tasks_key="data.tasks")
    # the run's config.json and checkpoints record the FSGWP weight it trains with, not None
    return dataclasses.replace(cfg, optim=dataclasses.replace(cfg.optim, geometry_coeff=geometry_coeff(cfg)))


def every(step: int, interval: int) -> bool:
    """Whether ``step`` is due for something done every ``interval`` steps (never when ``interval`` <= 0)."""
    return interval > 0 and step % interval == 0


# ------------------------------------------------------------------------------------------------ train
def train(cfg: TrainConfig, info: DistInfo) -> dict[str, Any]:
    """The whole recipe; returns ``{"run_dir", "checkpoint", "step", "val", "eval"}``."""
    t_start = time.time()
    cfg = checked_config(cfg)
    code = code_version()  # now, not when training ends: the checkout may change during a long run
    run_dir, device = resolve_run_dir(cfg, info), info.device

    # policy and data: one store, episode split, stats from the training episodes, cached features
    policy = build_policy(cfg)
    source = resolve_source(cfg, info, policy.config.camera_size)
    data = prepare_data(cfg, policy, source, info)
    t_prepared = time.time()
    # after the demo generation and feature precompute, so "auto" sees the cores free for training
    configure_threads(cfg.threads, world_size=info.world_size)
    buffers = make_bc_buffers(cfg, data, policy, info)
    num_train_frames = data.num_train_frames
    steps_per_epoch, total_steps = count_steps(cfg, num_train_frames, info.world_size)

    # loss, optimizer, schedule, EMA; resume restores them all
    if cfg.init_from:
        init_weights_from(policy, cfg.init_from)
    policy.to(device)
    if cfg.compile:
        policy.compile_nets()  # in place, same state-dict keys; final_eval loads an eager copy
    loss_module = make_loss_module(policy, cfg).to(device)
    optimizer = make_optimizer(policy, cfg)
    scheduler = make_scheduler(optimizer, total_steps, cfg)
    ema = WeightEMA(policy, cfg.optim.ema_decay) if cfg.optim.ema_decay > 0 else None
    step, best = 0, None
    if cfg.resume:
        step, best = restore_training(run_dir, cfg, policy, optimizer, scheduler, buffers.streams, ema)
    step_fn = distributed(TrainStep(loss_module), info)
    saver = BCCheckpointer(
        run_dir, cfg, policy, optimizer, scheduler, data.stats, buffers.streams, ema,
        steps_per_epoch, total_steps, info.world_size, device,
    )  # fmt: skip

    logger = make_logger(cfg.log, run_dir, config=cfg) if info.is_main else None
    if info.is_main:
        write_run_config(run_dir, cfg, policy)
        trainable = sum(t for t, _ in policy.parameter_counts().values())
        print(
            f"[offline_bc] run {run_dir} | {cfg.model}/{cfg.actor} {trainable / 1e6:.2f}M trainable | "
            f"{data.store.num_episodes} episodes ({len(data.split.split.train)} train), {num_train_frames} "
            f"train frames | {total_steps} steps x {cfg.optim.batch_size} x {info.world_size} | device "
            f"{device} amp={cfg.amp} threads={torch.get_num_threads()}",
            flush=True,
        )

    # the loop
    val_metrics: dict | None = None
    show = cfg.log.progress and info.is_main
    bar = tqdm(total=total_steps, initial=step, desc="train", unit="step", disable=not show)
    meter = SampleRate()
    step_fn.train()
    stopped_by = None
    try:
        with stop_on_signal("offline_bc") as stop:
            while step < total_steps:
                if stop_requested_anywhere(stop, info):  # between two steps: weights, optimizer,
                    stopped_by = stop.signal_name or "a signal on another rank"  # schedule and step agree
                    break
                batch = buffers.train.sample().to(device)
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
                meter.add(batch.shape[0] * info.world_size)
                bar.update(1)
                if logger is not None and (every(step, cfg.log.log_every) or step == total_steps):
                    rate = meter.rate()
                    lr = scheduler.get_last_lr()[0]
                    log_train_step(logger, step, loss, losses, grad_norm=grad_norm, lr=lr, samples_per_s=rate)
                    bar.set_postfix(loss=f"{loss.item():.4f}", sps=f"{rate:.1f}")
                at_val, at_ckpt = every(step, cfg.val_every), every(step, cfg.checkpoint_every)
                if (at_val or step == total_steps) and buffers.val is not None:
                    with ema_weights(policy, ema):
                        val_metrics = evaluate_batches(step_fn, buffers.val, cfg.val_batches, device, cfg.amp)
                    if logger is not None:
                        for k, v in val_metrics.items():
                            logger.log_scalar(f"val_{k}", v, step=step)
                sim = None
                if info.is_main and every(step, cfg.sim_eval_every) and step < total_steps:
                    with ema_weights(policy, ema):
                        sim = periodic_eval(policy, cfg, run_dir, step, logger)
                if info.is_main and (at_ckpt or at_val or sim is not None or step == total_steps):
                    path = saver.save(step, val_metrics, best)
                    best = update_best(run_dir, path, step, best, cfg, val_metrics, sim)
                    prune_checkpoints(run_dir, keep=2)
                barrier(info) if (at_ckpt or at_val) else None
            if stopped_by is None and stop_requested_anywhere(stop, info):  # during the last step
                stopped_by = stop.signal_name or "a signal on another rank"
    finally:
        bar.close()
    if stopped_by is not None:
        saved = saver.save_on_stop(step, val_metrics, best, info)
        where = f"saved {saved}" if saved is not None else "nothing to save (no step done)"
        raise StopRequested(
            f"[offline_bc] stopped by {stopped_by} at step {step}/{total_steps}; {where}; resume with: "
            f"python -m stemvla.recipes.offline_bc resume=true run_name={run_dir.name} out_dir={cfg.out_dir}",
            stopped_by if stopped_by.startswith("SIG") else "SIGTERM",
        )

    # evaluate the selected checkpoint, plot, summarise
    result: dict[str, Any] = {
        "run_dir": str(run_dir),
        "step": step,
        "val": val_metrics,
        "prepare_time_s": round(t_prepared - t_start, 1),  # demos (when generated), stats, features
        "train_time_s": round(time.time() - t_prepared, 1),  # the training loop and its evaluations
        "data": data.provenance(),
        "code": code,
    }
    if info.distributed:
        result["ddp"] = check_ranks_agree(policy, run_dir, info)
    if not info.is_main:
        return result
    best_ckpt = resolve_checkpoint(run_dir, prefer=BEST)
    result["checkpoint"] = str(best_ckpt)
    if cfg.final_eval:
        result["eval"] = final_eval(cfg, run_dir, best_ckpt, step, logger)
    plot_run(run_dir, result.get("eval"))
    result["wall_time_s"] = round(time.time() - t_start, 1)
    write_summary(run_dir, result)
    print(f"[offline_bc] done in {result['wall_time_s'] / 60:.1f} min; run directory {run_dir}")
    return result


# ------------------------------------------------------------------------------------------------ eval
def periodic_eval(policy: nn.Module, cfg: TrainConfig, run_dir: Path, step: int, logger: Any) -> dict:
    """Simulator evaluation on held-out init states (the last ``sim_eval_episodes`` of the 50)."""
    from stemvla.evaluation import evaluate_policy

    ecfg = dataclasses.replace(
        cfg.eval,
        num_episodes=cfg.sim_eval_episodes,
        init_state_offset=50 - cfg.sim_eval_episodes,
        num_videos=0,
    )
    out_dir = run_dir / "periodic_eval" / f"step_{step:07d}"
    summary = evaluate_policy(policy, ecfg, out_dir=out_dir, progress=False)
    policy.train()
    if logger is not None:
        logger.log_scalar("eval_success_rate", summary["success_rate"], step=step)
    return summary


def final_eval(cfg: TrainConfig, run_dir: Path, ckpt: Path, step: int, logger: Any) -> dict[str, Any]:
    """Evaluate the selected checkpoint with ``cfg.eval``; prints and writes the success table."""
    from stemvla.evaluation import evaluate_policy, markdown_table
    from stemvla.training import load_policy, resolve_eval_device, trained_device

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
