"""Held-out action error of trained runs against the number of integration / denoising steps.

For each run, rebuilds the run's own validation split (same data, ``val_fraction`` and seed as its
``config.json``), samples ``--batches`` batches of ``--batch-size`` frames without replacement, and
for each step count reports the mean ``|sampled chunk - label|`` in action units, over the arm's
dimensions and the gripper's, padded steps past an episode's end left out. The sampler noise is
seeded per batch, so every step count sees the same batches and the same initial noise.

``--still-history`` asks how much a policy reads motion from its history: every batch is sampled
again, same seeds, with each history frame replaced by the current one
(``stemvla.evaluation.still_history``, what ``python -m stemvla.recipes.evaluate <run>
still_history=true`` does in closed loop), and the table adds that error and the mean ``|chunk with
still history - chunk|`` (the shift, arm dimensions). A policy without the history encoder shifts
by exactly 0.

``--instruction swapped`` (or ``blank``) asks the same of the language: every batch is sampled again,
same seeds, with each frame's instruction replaced by the next distinct instruction of the run's data
(``blank``: the empty string), and the table adds that error and the arm shift. A policy that ignores
its instruction shifts by exactly 0; on one-task data there is no other instruction to swap in.

This is the offline check behind the "integration steps" figures in ``docs/results/flow-actor.md``; it does
not predict LIBERO success (a policy can be closer to the labels and succeed less), so use it to
choose what to evaluate, not instead of ``python -m stemvla.recipes.evaluate``.

Example:
    python bench/action_error.py runs/ablation/intact-flow runs/ablation/no_fsgwp-dit
    python bench/action_error.py runs/my-run --steps 1 2 10 --batches 2 --batch-size 32
    python bench/action_error.py runs/ablation/intact-flow-seed1 --steps 2 --still-history
    python bench/action_error.py runs/goal-suite --steps 10 --instruction swapped
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import torch
from tensordict import NonTensorData, NonTensorStack

from stemvla import keys
from stemvla.configs.train import TrainConfig
from stemvla.data.replay_buffer import make_train_val_buffers
from stemvla.evaluation import actor_settings, still_history, with_actor_settings
from stemvla.training import (
    RunError,
    configure_threads,
    init_distributed,
    load_policy,
    read_checkpoint_config,
    resolve_checkpoint,
)
from stemvla.training.bc_data import make_validation_buffer, resolve_source
from stemvla.training.features import frame_features


def validation_batches(run: str | Path, *, num_batches: int, batch_size: int) -> tuple[Any, list, str]:
    """The run's policy (eval mode), ``num_batches`` batches of its validation split, its checkpoint."""
    checkpoint = resolve_checkpoint(run)
    saved = read_checkpoint_config(checkpoint)
    if "train" not in saved:
        raise RunError(f"{checkpoint}: config.json has no 'train' section (not an offline_bc checkpoint)")
    cfg = TrainConfig.from_dict(saved["train"])
    policy = load_policy(checkpoint).eval()
    source = resolve_source(cfg, init_distributed("cpu"), policy.config.camera_size)
    kwargs = dict(batch_size=batch_size, history=policy.config.history_len, chunk=policy.config.chunk_size)
    split = make_train_val_buffers(source, val_fraction=cfg.data.val_fraction, seed=cfg.seed, **kwargs)
    if not len(split.split.val):
        raise RunError(
            f"{run}: its data has no validation episodes (data.val_fraction={cfg.data.val_fraction})"
        )
    features = frame_features(cfg, policy, split.store)
    val = make_validation_buffer(cfg, split.store, split.split.val, features=features, **kwargs)
    return policy, [val.sample() for _ in range(num_batches)], str(checkpoint)


@torch.no_grad()
def sampled_chunks(policy: torch.nn.Module, batches: list, num_steps: int) -> list[torch.Tensor]:
    """The policy's chunk for every batch with ``num_steps`` steps, the sampler seeded per batch."""
    sampler = with_actor_settings(policy, {"num_inference_steps": str(num_steps)})
    chunks = []
    for seed, batch in enumerate(batches):
        label = batch[keys.ACTION_CHUNK]
        predicted = sampler(batch.exclude(keys.ACTION_CHUNK), seed=seed)[keys.ACTION_CHUNK]
        if predicted.shape != label.shape:
            raise RunError(
                f"sampled chunk {tuple(predicted.shape)} does not match the label {tuple(label.shape)}"
            )
        chunks.append(predicted)
    return chunks


def masked_abs_mean(batches: list, chunks: list, targets: list | None = None) -> dict[str, float]:
    """Mean ``|chunk - target|`` (target: the label) over unpadded steps, ``{"arm", "gripper"}``."""
    totals = {"arm": 0.0, "gripper": 0.0}
    counts = {"arm": 0.0, "gripper": 0.0}
    for i, (batch, predicted) in enumerate(zip(batches, chunks, strict=True)):
        target = batch[keys.ACTION_CHUNK] if targets is None else targets[i]
        pad = batch.get(keys.ACTION_IS_PAD, None)  # [B, n], True past the episode end
        valid = (torch.ones(target.shape[:-1]) if pad is None else (~pad).float())[..., None]
        error = (predicted - target).abs()
        for part, dims in (("arm", slice(0, -1)), ("gripper", slice(-1, None))):
            part_error = error[..., dims]
            totals[part] += float((part_error * valid).sum())
            counts[part] += float(valid.sum()) * part_error.shape[-1]
    return {part: totals[part] / max(counts[part], 1.0) for part in totals}


def chunk_error(policy: torch.nn.Module, batches: list, num_steps: int) -> dict[str, float]:
    """Mean absolute error of the sampled chunks, ``{"arm": ..., "gripper": ...}`` (action units)."""
    return masked_abs_mean(batches, sampled_chunks(policy, batches, num_steps))


def history_reliance(policy: torch.nn.Module, batches: list, num_steps: int) -> dict[str, float]:
    """Error with the recorded and with a still history, and the arm shift between the two chunks."""
    recorded = sampled_chunks(policy, batches, num_steps)
    still_batches = [still_history(batch) for batch in batches]
    still = sampled_chunks(policy, still_batches, num_steps)
    return {
        **masked_abs_mean(batches, recorded),
        **{f"{part}_still": v for part, v in masked_abs_mean(batches, still).items()},
        "arm_shift": masked_abs_mean(batches, still, recorded)["arm"],
    }


def replace_instructions(batch: Any, mode: str) -> Any:
    """The batch with each frame's instruction swapped for the next distinct one (or blanked)."""
    texts = list(batch[keys.INSTRUCTION].tolist())
    distinct = sorted(set(texts))
    if mode == "blank":
        new = [""] * len(texts)
    elif len(distinct) < 2:
        raise RunError("--instruction swapped: the batch has one instruction, nothing to swap in")
    else:
        new = [distinct[(distinct.index(t) + 1) % len(distinct)] for t in texts]
    out = batch.clone(False)
    out[keys.INSTRUCTION] = NonTensorStack(*(NonTensorData(t) for t in new), batch_size=batch.batch_size)
    return out


def instruction_reliance(
    policy: torch.nn.Module, batches: list, num_steps: int, mode: str
) -> dict[str, float]:
    """Error with the own and with a ``swapped``/``blank`` instruction, and the arm shift between them."""
    own = sampled_chunks(policy, batches, num_steps)
    other = sampled_chunks(policy, [replace_instructions(b, mode) for b in batches], num_steps)
    return {
        **masked_abs_mean(batches, own),
        **{f"{part}_other": v for part, v in masked_abs_mean(batches, other).items()},
        "arm_shift": masked_abs_mean(batches, other, own)["arm"],
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", help="run or checkpoint directories of offline_bc")
    p.add_argument("--steps", nargs="+", type=int, default=[1, 2, 5, 10, 20, 50])
    p.add_argument("--batches", type=int, default=4)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: the recipe's choice)")
    p.add_argument("--still-history", action="store_true", help="also sample with a still history")
    p.add_argument(
        "--instruction",
        choices=["own", "swapped", "blank"],
        default="own",
        help="also sample with other text",
    )
    args = p.parse_args()
    configure_threads(args.threads)
    header = "| run | actor | steps | arm mean abs error | gripper mean abs error |"
    if args.still_history:
        header += " arm error, still history | gripper error, still history | arm shift |"
    if args.instruction != "own":
        header += f" arm error, {args.instruction} | gripper error, {args.instruction} | arm shift |"
    lines = [header, "|---" * header.count(" | ") + "|---|"]
    for run in args.runs:
        policy, batches, checkpoint = validation_batches(
            run, num_batches=args.batches, batch_size=args.batch_size
        )
        actor = (actor_settings(policy) or {}).get("class", "?")
        print(f"{run}: {checkpoint}, {len(batches)} x {args.batch_size} validation frames", flush=True)
        for steps in args.steps:
            if args.instruction != "own":
                err = instruction_reliance(policy, batches, steps, args.instruction)
                cells = " | ".join(
                    f"{err[k]:.4f}" for k in ("arm", "gripper", "arm_other", "gripper_other", "arm_shift")
                )
            elif args.still_history:
                err = history_reliance(policy, batches, steps)
                cells = " | ".join(
                    f"{err[k]:.4f}" for k in ("arm", "gripper", "arm_still", "gripper_still", "arm_shift")
                )
            else:
                err = chunk_error(policy, batches, steps)
                cells = f"{err['arm']:.4f} | {err['gripper']:.4f}"
            lines.append(f"| {run} | {actor} | {steps} | {cells} |")
            print(lines[-1], flush=True)
    print("\n" + "\n".join(lines))


if __name__ == "__main__":
    main()
