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
on a rebuilt collector (:class:`~stemvla.rl.collector.SeededCollection`). Greedy
success is measured on held-out init states (LIBERO: the first ``eval_init_states`` of the task's
list, never used for training; toy: a disjoint seed stream) before, during and after training.

The blocks are in :mod:`stemvla.rl`; this script puts them together: config, collector, policy and
critic, loss, then the loop (collect, update, log, checkpoint, evaluate).

Example:
    >>> parse_args(["quick", "model.actor=flow"]).model.actor
    'flow'
"""

from __future__ import annotations

import dataclasses
import functools
import json
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import torch
from torchrl.objectives.value import GAE
from tqdm.auto import tqdm

from stemvla.configs import cli
from stemvla.configs.rl import RL_PRESETS, RLConfig, rl_config
from stemvla.modules.actors import ChainActor
from stemvla.modules.critic import ValueHead
from stemvla.objectives.rl import DenoisingPPOLoss, add_values, group_advantage
from stemvla.rl.checkpoint import Learner, resolve_run_dir, restore_checkpoint, save_rl_checkpoint
from stemvla.rl.checks import check_rl_config
from stemvla.rl.collector import SeededCollection, make_collector
from stemvla.rl.envs import DECISION_COUNT
from stemvla.rl.evaluation import evaluate, paired_change
from stemvla.rl.metrics import RunMetrics, plot_metrics, rollout_stats
from stemvla.rl.policy import build_policy, executed_prefix
from stemvla.rl.update import ppo_update
from stemvla.training import (
    StopRequested,
    atomic_write_text,
    fused_adamw_ok,
    resolve_device,
    resumed_train_config,
    run_cli,
    seed_everything,
    stop_on_signal,
)

__all__ = ["console_main", "help_text", "main", "parse_args", "parse_overrides", "resumed_config", "train"]


def train(cfg: RLConfig, *, log_fn: Callable[[dict], None] | None = None) -> dict[str, Any]:
    """Run the recipe; returns a summary with held-out (and training) greedy success before/after."""
    check_rl_config(cfg)
    if cfg.run.threads:
        torch.set_num_threads(int(cfg.run.threads))
    seed_everything(cfg.run.seed)
    run_dir = resolve_run_dir(cfg)
    atomic_write_text(run_dir / "rl_config.json", json.dumps(cfg.to_dict(), indent=2, default=str))
    metrics = RunMetrics(run_dir, cfg)
    a, t = cfg.algo, cfg.train

    # policy (rollout: stochastic chain, evaluation: greedy) and critic
    device = resolve_device(cfg.run.device)
    policy = build_policy(cfg, pretrain=not cfg.run.resume)  # resume: the weights come from the checkpoint
    policy.to(device)
    critic = ValueHead.for_policy(policy, hidden_dim=128).to(device) if a.advantage == "gae" else None
    chain_actor = ChainActor(
        policy.actor, a.ft_steps, x0_clip=cfg.model.flow_x0_clip, explore_frozen=a.explore_frozen
    )
    rollout_policy = executed_prefix(policy.with_actor(chain_actor), cfg)
    greedy_policy = policy.with_actor(chain_actor.greedy())  # evaluate() executes its prefix
    # loss and optimizers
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
        kl_coeff=a.kl_coeff,
    )
    loss.to(device)  # its own buffers (clip coefficients); the policy and critic are there already
    actor_params = list(loss.actor_parameters())
    opt_actor = torch.optim.AdamW(
        actor_params, lr=t.actor_lr, weight_decay=t.weight_decay, fused=fused_adamw_ok(actor_params)
    )
    opt_critic = None
    if critic is not None:
        critic_params = list(loss.critic_parameters())
        opt_critic = torch.optim.AdamW(critic_params, lr=t.critic_lr, fused=fused_adamw_ok(critic_params))
    gen = torch.Generator().manual_seed(cfg.run.seed)  # minibatch order; resume restores its state
    learner = Learner(policy, critic, chain_actor, opt_actor, opt_critic, gen)
    # resume, then the held-out success of the starting policy
    it, history = (0, {})
    if cfg.run.resume:
        it, history = restore_checkpoint(run_dir, cfg, learner, device)
    if "before" not in history:
        history["before"] = evaluate(cfg, greedy_policy, video_dir=run_dir / "videos" / "before")
        if cfg.eval.train_episodes:
            history["before_train"] = evaluate(
                cfg, greedy_policy, split="train", episodes=cfg.eval.train_episodes
            )
        metrics.log({f"eval/{k}": v for k, v in history["before"].items()}, it)

    # advantages and the seeded collection
    gae = GAE(gamma=a.gamma, lmbda=a.lmbda, value_network=None)
    mc, tails = None, {}  # tails: GRPO episodes cut by a batch end, joined to the next batch
    if a.advantage == "grpo":
        from torchrl.objectives.llm import MCAdvantage

        # a success episode returns 1, a failure 0: a group's mean in (0, 1) means both occurred
        bounds = (0.0, 1.0) if a.grpo_mixed_only else None
        mc = MCAdvantage(
            a.grpo_size, prompt_key="group_id", trajectory_return="sum", keep_return_bounds=bounds
        )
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
        with stop_on_signal("online_finetune") as stop:
            while collection is not None and it < t.iterations:
                batch, fault = collection.collect(it)
                batch = batch.to(device)
                stats = rollout_stats(batch)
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
                    data = group_advantage(batch, mc, step_key=DECISION_COUNT, tails=tails)
                    groups = mc.get_stats()
                    stats["rollout/groups_written"] = float(groups["written_groups"])  # cumulative
                    stats["rollout/groups_dropped"] = float(groups["dropped_groups"])
                if data is not None:
                    policy.train()
                    warm = opt_critic is not None and it < t.critic_warmup  # GRPO: no critic to warm up
                    stats.update(
                        ppo_update(loss, data, opt_actor, opt_critic, cfg, actor_step=not warm, generator=gen)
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
                    save_rl_checkpoint(run_dir, it, learner, cfg, history)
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
        path = save_rl_checkpoint(run_dir, it, learner, cfg, history)
        plot_metrics(run_dir)
        metrics.close()
        raise StopRequested(
            f"[online_finetune] stopped by {stopped_by} at iteration {it}/{t.iterations}; saved {path}; "
            f"resume with: python -m stemvla.recipes.online_finetune run.resume=true "
            f"run.run_name={run_dir.name} run.out_dir={cfg.run.out_dir}",
            stopped_by,
        )
    history["after"] = evaluate(cfg, greedy_policy, video_dir=run_dir / "videos" / "after")
    if cfg.eval.train_episodes:
        history["after_train"] = evaluate(cfg, greedy_policy, split="train", episodes=cfg.eval.train_episodes)
    metrics.log({f"eval/{k}": v for k, v in history["after"].items()}, it)
    path = save_rl_checkpoint(run_dir, it, learner, cfg, history)
    summary = {
        "run_dir": str(run_dir),
        "checkpoint": str(path),
        "iterations": it,
        "train_time_s": time.time() - t0,
    }
    summary.update(history)
    summary["paired"] = paired_change(history["before"], history["after"])
    atomic_write_text(run_dir / "summary.json", json.dumps(summary, indent=2))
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
    resumed = resumed_train_config(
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
    print(json.dumps({k: summary[k] for k in ("run_dir", "before", "after", "paired")}, indent=2), flush=True)
    return 0


def console_main() -> None:
    """The ``stemvla-finetune`` console script."""
    run_cli(main)


if __name__ == "__main__":
    console_main()
