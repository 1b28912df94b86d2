"""Training steps of the ``paper`` preset at its published sizes, random init: s/step, peak memory, parameters.

The paper preset names pretrained parts (VGGT-1B, MAE ViT-B/16, CLIP ViT-B/32 text). Here they are
built at the same sizes with random weights (:func:`random_init_overrides`: ``<part>.pretrained=None``,
still frozen), so nothing is downloaded and a step costs what the published model's does. Each step
is offline_bc's with ``train_config("paper")``: ``TrainStep`` (the loss weights of the run), forward,
backward, gradient clipping and the recipe's two-group AdamW, on a synthetic batch whose frozen VGGT
features are computed first, as the recipe trains from its feature cache (``data.cache_features``).
The VGGT pass per frame is timed too: it is what the cache precompute costs per dataset frame.

Prints one markdown table; ``--json PATH`` also writes it as JSON (``bench/gpu_check.sh`` reads it).

Usage:
    python bench/paper_train.py --steps 2 --batch 1 --threads 1        # CPU: ~13 GiB peak RSS
    python bench/paper_train.py --device cuda --steps 10 --batch 20 --amp
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import sys
import time
from contextlib import nullcontext
from typing import Any

import torch

from stemvla import keys
from stemvla.configs.train import train_config
from stemvla.policy import make_stemvla
from stemvla.policy.config import model_config
from stemvla.synthetic import synthetic_batch
from stemvla.training.bc_step import TrainStep, make_loss_module
from stemvla.training.optim import make_optimizer

PRETRAINED_PARTS = ("geometry", "image", "text")


def random_init_overrides(preset: str) -> dict[str, None]:
    """Model overrides that build ``preset``'s pretrained parts at their sizes with random init.

    Example:
        >>> random_init_overrides("paper")
        {'geometry.pretrained': None, 'image.pretrained': None, 'text.pretrained': None}
        >>> random_init_overrides("tiny")
        {}
    """
    cfg = model_config(preset)
    return {f"{p}.pretrained": None for p in PRETRAINED_PARTS if getattr(cfg, p).pretrained is not None}


def peak_rss_gib() -> float:
    """Peak resident memory of this process so far (``ru_maxrss`` is in KiB on Linux)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def cached_batch(policy: torch.nn.Module, batch: int, device: torch.device, amp: bool) -> tuple[Any, float]:
    """A synthetic batch with its VGGT features precomputed, and the VGGT seconds per frame."""
    td = synthetic_batch(policy.config, batch_size=batch).to(device)
    encoder = policy.geometry_encoder
    if encoder is None:
        return td, 0.0
    hist = td.pop(keys.HISTORY_IMAGE)
    frames = hist.flatten(0, 1)
    with torch.no_grad(), autocast(device, amp):
        start = time.perf_counter()
        feats = encoder(frames)
        _sync(device)
        per_frame = (time.perf_counter() - start) / frames.shape[0]
        td[keys.HISTORY_GEOMETRY] = feats.unflatten(0, hist.shape[:2]).float()
        td[keys.TARGET_FUTURE_GEOMETRY] = encoder(td[keys.TARGET_FUTURE_IMAGE]).float()
    return td, per_frame


def autocast(device: torch.device, enabled: bool) -> Any:
    return torch.autocast(device.type, dtype=torch.bfloat16) if enabled else nullcontext()


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def run(preset: str, steps: int, batch: int, device: str, amp: bool) -> dict[str, Any]:
    """Build ``preset`` (random init), run ``steps`` training steps, return the measurements."""
    dev = torch.device(device)
    cfg = train_config("paper", model=preset)
    cfg.optim.batch_size = batch
    torch.manual_seed(0)
    start = time.perf_counter()
    policy = make_stemvla(preset, actor=cfg.actor, **random_init_overrides(preset)).to(dev)
    build_s = time.perf_counter() - start
    counts = policy.parameter_counts()
    trainable = sum(t for t, _ in counts.values())
    frozen = sum(f for _, f in counts.values())
    step_fn = TrainStep(make_loss_module(policy, cfg)).to(dev)
    optimizer = make_optimizer(policy, cfg)
    td, vggt_s = cached_batch(policy, batch, dev, amp)
    policy.train()
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats(dev)
    times, losses = [], []
    for _ in range(steps):
        t0 = time.perf_counter()
        with autocast(dev, amp):
            loss, _ = step_fn(td)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.optim.grad_clip)
        optimizer.step()
        _sync(dev)
        times.append(time.perf_counter() - t0)
        losses.append(float(loss.detach()))
        print(
            f"[paper_train] step {len(times)}/{steps}: {times[-1]:.1f} s, loss {losses[-1]:.4f}", flush=True
        )
    if not all(torch.isfinite(torch.tensor(losses))):
        raise RuntimeError(f"paper_train: a training loss is not finite: {losses}")
    return {
        "preset": preset,
        "device": str(dev),
        "dtype": "bf16 autocast" if amp else "fp32",
        "batch": batch,
        "steps": steps,
        "params_total_M": round((trainable + frozen) / 1e6, 1),
        "params_trainable_M": round(trainable / 1e6, 1),
        "params_frozen_M": round(frozen / 1e6, 1),
        "build_s": round(build_s, 1),
        "vggt_s_per_frame": round(vggt_s, 3),
        # the first step also allocates the optimizer states: the median of the others when there are any
        "s_per_step": round(statistics.median(times[1:] or times), 3),
        "first_step_s": round(times[0], 3),
        "step_s": [round(t, 1) for t in times],
        "samples_per_s": round(batch / statistics.median(times[1:] or times), 3),
        "loss_first": round(losses[0], 4),
        "loss_last": round(losses[-1], 4),
        "peak_rss_GiB": round(peak_rss_gib(), 2),
        "peak_cuda_GiB": round(torch.cuda.max_memory_allocated(dev) / 2**30, 2)
        if dev.type == "cuda"
        else None,
        "threads": torch.get_num_threads(),
    }


def markdown(result: dict[str, Any]) -> str:
    """``result`` as a two-column markdown table."""
    lines = ["| measure | value |", "|---|---|"]
    lines += [f"| {k} | {v} |" for k, v in result.items() if v is not None]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--steps", type=int, default=2)
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument(
        "--amp", action="store_true", help="bf16 autocast (the paper train preset's amp=True)"
    )
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    parser.add_argument("--json", default="", help="also write the result to this JSON file")
    args = parser.parse_args(argv)
    if args.steps < 1 or args.batch < 1:
        parser.error(f"--steps and --batch must be >= 1, got {args.steps} and {args.batch}")
    if args.threads:
        torch.set_num_threads(args.threads)
    result = run(args.preset, args.steps, args.batch, args.device, args.amp)
    print(markdown(result))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
