"""Training throughput of StemVLA on this machine: samples/s and FLOP efficiency.

For each preset (``tiny``, ``small``), compute dtype (fp32, bf16 autocast, or ``fp32-bf16mm``: fp32
tensors whose matmuls oneDNN runs with bf16 inputs and fp32 accumulation,
``torch.backends.mkldnn.matmul.fp32_precision = "bf16"``) and frozen-feature mode
(``cached``: the VGGT features of history and future frames come precomputed in the batch, as the
offline_bc recipe does; ``recomputed``: the frozen VGGT encoder runs on raw frames every step), time
full training steps as offline_bc runs them (forward, backward, gradient clipping, the recipe's fused
AdamW) on a synthetic batch. FLOPs per step are counted once with
``torch.utils.flop_counter.FlopCounterMode``; the achieved FLOP/s is divided by the dense matmul peak
for the dtype used (fp32 matmul for fp32, bf16 matmul for bf16, fp32 matmul under the same oneDNN
setting for ``fp32-bf16mm``), measured just before and just after the case; the higher of the two
counts, as the peak of a shared machine moves from minute to minute.

``--ranks N`` runs each case as the recipe does under ``torchrun --nproc-per-node N``: N processes,
gloo DDP, ``--threads`` split between them, the global batch ``--batch`` split between them. Its
samples/s and FLOP/s are those of all ranks together, against the same single-process peak.

Example:
    python bench/train_throughput.py                        # tiny + small, all modes
    python bench/train_throughput.py --presets small --steps 5 --batch 32 --threads 2
    python bench/train_throughput.py --presets small --dtypes fp32 --features cached --graph eager compiled
    python bench/train_throughput.py --presets small --threads 2 --side-by-side 30   # vs the unfused step
    python bench/train_throughput.py --presets small --features cached --dtypes fp32 fp32-bf16mm --threads 2
    python bench/train_throughput.py --presets small --features cached --dtypes fp32 --threads 2 --ranks 1 2
    python bench/train_throughput.py --presets small --features cached --dtypes fp32 --threads 2 --batch 32 64
"""

from __future__ import annotations

import argparse
import itertools
import os
import socket
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager, nullcontext

import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from torch.utils.flop_counter import FlopCounterMode, sdpa_flop_count

from stemvla import keys, make_stemvla
from stemvla.configs.train import train_config
from stemvla.objectives import StemVLALoss, total_loss
from stemvla.synthetic import synthetic_batch
from stemvla.training.bc_step import TrainStep
from stemvla.training.optim import make_optimizer

# dtype name -> (bf16 autocast, oneDNN fp32 matmul precision)
DTYPES = {"fp32": (False, "ieee"), "bf16": (True, "ieee"), "fp32-bf16mm": (False, "bf16")}


@contextmanager
def fp32_matmul_precision(precision: str) -> Iterator[None]:
    """Set oneDNN's precision for fp32 matmuls (``"ieee"`` or ``"bf16"``) inside the block.

    Example:
        >>> with fp32_matmul_precision("bf16"):
        ...     torch.backends.mkldnn.matmul.fp32_precision
        'bf16'
    """
    backend = torch.backends.mkldnn.matmul
    old = backend.fp32_precision
    backend.fp32_precision = precision
    try:
        yield
    finally:
        backend.fp32_precision = old


def matmul_peak(dtype: torch.dtype, n: int = 2048, reps: int = 10) -> float:
    """Best-of dense ``n x n`` matmul FLOP/s for ``dtype`` (the roofline the training steps are compared to).

    Example:
        >>> matmul_peak(torch.float32, n=256, reps=2) > 0
        True
    """
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    a @ b
    best = float("inf")
    for _ in range(reps):
        t = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t)
    return 2 * n**3 / best


class _NoModules:
    """Stand-in for FlopCounterMode's ModuleTracker (it cannot hash TensorDict modules): global totals only."""

    parents = {"Global"}

    def __enter__(self) -> _NoModules:
        return self

    def __exit__(self, *args: object) -> None:
        return None


def _sdpa_cpu_flops(query, key, value, *args, **kwargs) -> int:
    return sdpa_flop_count(query, key, value)


def _sdpa_cpu_backward_flops(grad_out, query, key, value, *args, **kwargs) -> int:
    # model FLOPs (PaLM's MFU convention): backward = 2x forward; the kernel's recomputation of
    # the attention scores is not counted (torch's sdpa_backward_flop_count would add it)
    return 2 * sdpa_flop_count(query, key, value)


# FlopCounterMode has formulas for the CUDA attention kernels only: without these two entries the
# CPU flash-attention forward and backward count as 0 FLOPs (~8% of a `small` step).
_CPU_ATTENTION_FLOPS = {
    torch.ops.aten._scaled_dot_product_flash_attention_for_cpu: _sdpa_cpu_flops,
    torch.ops.aten._scaled_dot_product_flash_attention_for_cpu_backward: _sdpa_cpu_backward_flops,
}


def count_flops(fn) -> int:
    """Total FLOPs of ``fn()`` (forward and backward) counted by ``FlopCounterMode``.

    Example:
        >>> q = torch.randn(1, 1, 4, 8)
        >>> count_flops(lambda: torch.nn.functional.scaled_dot_product_attention(q, q, q))
        512
    """
    counter = FlopCounterMode(display=False, custom_mapping=_CPU_ATTENTION_FLOPS)
    counter.mod_tracker = _NoModules()
    with counter:
        fn()
    return counter.get_total_flops()


def make_batch(policy, batch: int, cached: bool):
    td = synthetic_batch(policy.config, batch_size=batch)
    if cached and policy.geometry_encoder is not None:
        with torch.no_grad():
            hist = td[keys.HISTORY_IMAGE]
            feats = policy.geometry_encoder(hist.flatten(0, 1)).unflatten(0, hist.shape[:2])
            td[keys.HISTORY_GEOMETRY] = feats.float()
            td[keys.TARGET_FUTURE_GEOMETRY] = policy.geometry_encoder(td[keys.TARGET_FUTURE_IMAGE]).float()
        del td[keys.HISTORY_IMAGE]
    return td


def bench_case(
    preset: str,
    dtype: str,
    cached: bool,
    batch: int,
    steps: int,
    warmup: int,
    compiled: bool = False,
    ranks: int = 1,
) -> dict:
    """One case; with ``ranks > 1`` in that many gloo DDP processes sharing the global ``batch``."""
    if ranks == 1:
        with fp32_matmul_precision(DTYPES[dtype][1]):
            return _bench_case(preset, dtype, cached, batch, steps, warmup, compiled)
    if batch % ranks:
        raise ValueError(f"--batch {batch} does not split over {ranks} ranks")
    threads = max(1, torch.get_num_threads() // ranks)
    with socket.socket() as sock:  # a free port for the process group's rendezvous
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "rank0.pt")
        args = (ranks, port, threads, out, preset, dtype, cached, batch // ranks, steps, warmup, compiled)
        mp.spawn(_rank_main, args=args, nprocs=ranks, join=True)
        result = torch.load(out, weights_only=True)  # a dict of numbers written by rank 0
    for key in ("samples_per_s", "best_samples_per_s", "gflop_per_step", "achieved_gflops"):
        result[key] *= ranks  # rank 0's share -> all ranks together
    result["batch"] = batch
    return result


def _rank_main(rank: int, ranks: int, port: int, threads: int, out: str, *case) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=ranks)
    torch.set_num_threads(threads)
    try:
        with fp32_matmul_precision(DTYPES[case[1]][1]):
            result = _bench_case(*case, ddp=True)
        if rank == 0:
            torch.save(result, out)
    finally:
        dist.destroy_process_group()


def _bench_case(
    preset: str,
    dtype: str,
    cached: bool,
    batch: int,
    steps: int,
    warmup: int,
    compiled: bool,
    ddp: bool = False,
) -> dict:
    """Time one case in this process (inside the dtype's ``fp32_matmul_precision``, set by the caller)."""
    bf16 = DTYPES[dtype][0]
    torch.manual_seed(0)
    policy = make_stemvla(preset)
    loss_fn = StemVLALoss(policy)
    cfg = train_config("default")
    opt = make_optimizer(policy, cfg)  # the recipe's: two groups, fused AdamW
    td = make_batch(policy, batch, cached)
    ctx = (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if bf16 else nullcontext
    train_step = TrainStep(loss_fn)  # what the recipe runs (and wraps in DDP)

    def step(module: torch.nn.Module) -> None:
        with ctx():
            loss, _ = module(td)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.optim.grad_clip)  # as the recipe does
        opt.step()

    # eagerly, one rank's share; compiled kernels would bypass the counter (the FLOPs are the same)
    flops = count_flops(lambda: step(train_step))
    if ddp:
        train_step = torch.nn.parallel.DistributedDataParallel(train_step)
    if compiled:
        policy.compile_nets()
    t0 = time.perf_counter()
    for _ in range(max(warmup, 2 if compiled else 0)):  # compiled: forward and backward graphs
        step(train_step)
    warmup_s = time.perf_counter() - t0
    times = []
    for _ in range(steps):
        if ddp:
            dist.barrier()  # every rank starts the timed step together
        t = time.perf_counter()
        step(train_step)
        times.append(time.perf_counter() - t)
    best = min(times)
    median = sorted(times)[len(times) // 2]
    return {
        "preset": preset,
        "dtype": dtype,
        "features": "cached" if cached else "recomputed",
        "graph": "compiled" if compiled else "eager",
        "ranks": dist.get_world_size() if ddp else 1,
        "warmup_s": warmup_s,
        "batch": batch,
        "samples_per_s": batch / median,
        "best_samples_per_s": batch / best,
        "gflop_per_step": flops / 1e9,
        "achieved_gflops": flops / best / 1e9,
    }


def side_by_side(preset: str, batch: int, reps: int) -> dict[str, list[float]]:
    """Step times of the current step and of the unfused step, alternated in one process.

    The unfused step (the step before the fused kernels) differs only in kernels: GPT-2's
    Python-level ``gelu_new`` and a for-loop AdamW (same groups and hyper-parameters). Both clip gradients; fp32, cached features. Alternating
    the two steps makes them share the machine's load, so their ratio is meaningful on noisy cores.
    """
    from transformers.activations import ACT2FN

    torch.manual_seed(0)
    policy = make_stemvla(preset)
    loss_fn = StemVLALoss(policy)
    td = make_batch(policy, batch, True)
    cfg = train_config("default")
    new_opt = make_optimizer(policy, cfg)
    old_opt = torch.optim.AdamW(
        [{"params": g["params"], "lr": g["lr"]} for g in new_opt.param_groups],
        betas=cfg.optim.betas,
        weight_decay=cfg.optim.weight_decay,
        fused=False,
        foreach=False,
    )
    mlps = [block.mlp for block in policy.encoder.module[-1].net.gpt2.h]
    variants = {
        "unfused step": (ACT2FN["gelu_new"], old_opt),
        "current step": (ACT2FN["gelu_pytorch_tanh"], new_opt),
    }

    def step(act: torch.nn.Module, opt: torch.optim.Optimizer) -> float:
        for mlp in mlps:
            mlp.act = act
        t = time.perf_counter()
        loss = total_loss(loss_fn(td))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.optim.grad_clip)
        opt.step()
        return time.perf_counter() - t

    for act, opt in variants.values():  # warm-up, also allocates the optimizer states
        step(act, opt)
        step(act, opt)
    times: dict[str, list[float]] = {name: [] for name in variants}
    for _ in range(reps):
        for name, (act, opt) in variants.items():
            times[name].append(step(act, opt))
    return times


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--presets", nargs="+", default=["tiny", "small"])
    p.add_argument("--batch", nargs="+", type=int, default=[32], help="global batch sizes, one case each")
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    p.add_argument("--dtypes", nargs="+", default=["fp32", "bf16"], choices=list(DTYPES))
    p.add_argument("--features", nargs="+", default=["cached", "recomputed"])
    p.add_argument(
        "--graph",
        nargs="+",
        default=["eager"],
        choices=["eager", "compiled"],
        help="compiled: compile_nets()",
    )
    p.add_argument(
        "--ranks",
        nargs="+",
        type=int,
        default=[1],
        help="gloo DDP processes per case (threads and global batch split between them)",
    )
    p.add_argument(
        "--side-by-side",
        type=int,
        default=0,
        metavar="REPS",
        help="instead: alternate the current and the unfused step REPS times on the first preset",
    )
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.side_by_side:
        batch = args.batch[0]
        times = side_by_side(args.presets[0], batch, args.side_by_side)
        print(f"{args.presets[0]}, batch {batch}, fp32, cached, threads={torch.get_num_threads()}")
        print("| step | median ms | best ms | samples/s (median) |\n|---|---|---|---|")
        for name, ts in times.items():
            med = sorted(ts)[len(ts) // 2]
            print(f"| {name} | {med * 1e3:.0f} | {min(ts) * 1e3:.0f} | {batch / med:.1f} |")
        old, new = (sorted(ts)[len(ts) // 2] for ts in times.values())
        print(f"median speed-up: {old / new:.3f}x")
        return

    def peak(name: str) -> float:
        bf16, precision = DTYPES[name]
        with fp32_matmul_precision(precision):
            return matmul_peak(torch.bfloat16 if bf16 else torch.float32)

    print(
        f"threads={torch.get_num_threads()} matmul peak: "
        + ", ".join(f"{name} {peak(name) / 1e9:.0f} GFLOP/s" for name in args.dtypes)
    )
    rows = []
    for preset in args.presets:
        for graph in args.graph:
            for dtype in args.dtypes:
                for feat in args.features:
                    for ranks, batch in itertools.product(args.ranks, args.batch):
                        before = peak(dtype)  # the peak moves on shared machines: measure it around each case
                        r = bench_case(
                            preset,
                            dtype,
                            feat == "cached",
                            batch,
                            args.steps,
                            args.warmup,
                            compiled=graph == "compiled",
                            ranks=ranks,
                        )
                        r["peak_gflops"] = max(before, peak(dtype)) / 1e9  # the higher: the lower fraction
                        r["peak_fraction"] = r["achieved_gflops"] / r["peak_gflops"]
                        rows.append(r)
                        print(
                            f"  {preset:5s} {graph:8s} {dtype} {feat:10s} ranks={ranks} batch={batch}: "
                            f"{r['samples_per_s']:7.1f} samples/s ({r['gflop_per_step']:.1f} GFLOP/step, "
                            f"{r['achieved_gflops']:.0f} GFLOP/s, {100 * r['peak_fraction']:.0f}% of {r['peak_gflops']:.0f}, "
                            f"warm-up {r['warmup_s']:.0f} s)",
                            flush=True,
                        )
    print()
    print(
        "| preset | graph | dtype | frozen features | ranks x threads | batch | samples/s (median) | GFLOP/step "
        "| GFLOP/s (best) | peak GFLOP/s | % of matmul peak | warm-up s |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    threads = torch.get_num_threads()
    for r in rows:
        split = f"{r['ranks']} x {max(1, threads // r['ranks'])}"
        print(
            f"| {r['preset']} | {r['graph']} | {r['dtype']} | {r['features']} | {split} | {r['batch']} | "
            f"{r['samples_per_s']:.1f} | {r['gflop_per_step']:.1f} | {r['achieved_gflops']:.0f} | "
            f"{r['peak_gflops']:.0f} | {100 * r['peak_fraction']:.0f}% | {r['warmup_s']:.0f} |"
        )


if __name__ == "__main__":
    main()
