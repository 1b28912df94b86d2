"""Attention on the CPU: torch's SDPA against the matmul path of ``stemvla.modules.attention``.

Two tables, both measured side by side in one process (the two variants alternate, so they share
the machine's load):

1. **per call**: every attention call of one ``small`` training step (forward + backward), grouped
   by shape, timed alone with SDPA and with ``softmax(q k^T) v`` as matmuls;
2. **training step**: the whole step as ``offline_bc`` runs it (synthetic batch, cached features,
   fused AdamW), with the library's dispatch (matmuls while training on CPU) and inside
   :func:`stemvla.modules.attention.sdpa_only`.

Example:
    python bench/attention.py                      # small, batch 32, 2 threads
    python bench/attention.py --preset tiny --batch 8 --rounds 5
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections import Counter
from pathlib import Path

import torch
import torch.nn.functional as F

import stemvla.modules.attention as attention_module
from stemvla.configs.train import train_config
from stemvla.modules.attention import sdpa_only
from stemvla.objectives import StemVLALoss
from stemvla.policy import make_stemvla
from stemvla.training.bc_step import TrainStep
from stemvla.training.optim import make_optimizer

sys.path.insert(0, str(Path(__file__).resolve().parent))
from train_throughput import make_batch  # noqa: E402  (a sibling bench script)


def training_step(preset: str, batch: int):
    torch.manual_seed(0)
    policy = make_stemvla(preset)
    cfg = train_config("default")
    step_fn = TrainStep(StemVLALoss(policy))
    optimizer = make_optimizer(policy, cfg)
    td = make_batch(policy, batch, cached=True)  # cached VGGT features, as the recipe trains

    def step() -> None:
        loss, _ = step_fn(td)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.optim.grad_clip)
        optimizer.step()

    return step


def attention_calls(step) -> Counter:
    """Shapes ``(q, k, mask kind)`` of the attention calls the matmul path gets in one step."""
    calls: Counter = Counter()
    inner = attention_module._matmul_attention

    def record(q, k, v, mask, *args):
        kind = "none" if mask is None else ("bool" if mask.dtype == torch.bool else "float")
        calls[(tuple(q.shape), tuple(k.shape), kind, tuple(mask.shape) if mask is not None else None)] += 1
        return inner(q, k, v, mask, *args)

    attention_module._matmul_attention = record
    try:
        step()
    finally:
        attention_module._matmul_attention = inner
    return calls


def _time(fn, reps: int) -> float:
    fn()
    start = time.perf_counter()
    for _ in range(reps):
        fn()
    return (time.perf_counter() - start) / reps * 1e3


def per_call_table(calls: Counter, rounds: int) -> None:
    print("| q shape | k shape | mask | calls per step | SDPA ms | matmuls ms | speed-up |")
    print("|---|---|---|---|---|---|---|")
    total_sdpa = total_matmul = 0.0
    for (q_shape, k_shape, kind, mask_shape), count in sorted(calls.items(), key=lambda kv: -kv[1]):
        g = torch.Generator().manual_seed(0)
        q = torch.randn(q_shape, generator=g, requires_grad=True)
        k = torch.randn(k_shape, generator=g, requires_grad=True)
        v = torch.randn(k_shape, generator=g, requires_grad=True)
        mask = None
        if kind == "bool":
            mask = torch.rand(mask_shape, generator=g) > 0.2
            mask[..., 0] = True
        elif kind == "float":
            mask = torch.randn(mask_shape, generator=g)
        grad = torch.randn(q_shape[:-1] + k_shape[-1:], generator=g)

        def sdpa(q=q, k=k, v=v, mask=mask, grad=grad) -> None:
            F.scaled_dot_product_attention(q, k, v, attn_mask=mask).backward(grad)

        def matmuls(q=q, k=k, v=v, mask=mask, grad=grad) -> None:
            attention_module.attention(q, k, v, attn_mask=mask).backward(grad)

        times: dict[str, list[float]] = {"sdpa": [], "matmul": []}
        for _ in range(rounds):
            times["sdpa"].append(_time(sdpa, 5))
            times["matmul"].append(_time(matmuls, 5))
        a, b = statistics.median(times["sdpa"]), statistics.median(times["matmul"])
        total_sdpa, total_matmul = total_sdpa + count * a, total_matmul + count * b
        print(f"| {list(q_shape)} | {list(k_shape)} | {kind} | {count} | {a:.2f} | {b:.2f} | {a / b:.2f}x |")
    print(
        f"| **all calls of a step** | | | {sum(calls.values())} | {total_sdpa:.1f} | {total_matmul:.1f} | "
        f"{total_sdpa / total_matmul:.2f}x |"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="small")
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=9, help="alternations of the two variants")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    step = training_step(args.preset, args.batch)
    calls = attention_calls(step)
    print(f"\n{args.preset}, batch {args.batch}, {args.threads} threads, torch {torch.__version__}\n")
    print("Attention calls of one training step, forward + backward each (median of rounds):\n")
    per_call_table(calls, args.rounds)

    times: dict[str, list[float]] = {"matmul": [], "sdpa": []}
    for _ in range(args.rounds):
        times["matmul"].append(_time(step, 2))
        with sdpa_only():
            times["sdpa"].append(_time(step, 2))
    a, b = statistics.median(times["sdpa"]), statistics.median(times["matmul"])
    print("\nWhole training step (median ms of rounds x 2 steps):\n")
    print("| attention | step ms | samples/s |")
    print("|---|---|---|")
    print(f"| SDPA everywhere (`sdpa_only()`) | {a:.0f} | {args.batch / a * 1e3:.1f} |")
    print(f"| matmuls while training on CPU (library default) | {b:.0f} | {args.batch / b * 1e3:.1f} |")
    print(f"\nspeed-up of the step: {a / b:.3f}x")


if __name__ == "__main__":
    main()
