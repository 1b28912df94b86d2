"""Decision latency (ms per action chunk) of the StemVLA inference policy.

For each preset and history length T it times one decision two ways:

* ``recomputed``: the T history frames go through the frozen VGGT encoder at every decision;
* ``cached``: only the new frame goes through VGGT, the other T-1 features come from the cache
  (what the env's feature-cache transform does), so the encoder cost does not grow with T.

Prints a markdown table and the ratio latency(T=8)/latency(T=1) with the cache (target <= 1.15).
``--actors`` times other action heads on the same weights of the rest: ``kind:steps``, e.g. the DiT
with 10 DDIM steps against the flow actor with 2 Euler steps (the settings that reach the same success
on the default protocol, docs/results/flow-actor.md).

Usage:
    python bench/policy_latency.py                       # tiny + small on CPU, fp32 and bf16
    python bench/policy_latency.py --presets small --repeats 20
    python bench/policy_latency.py --presets paper --device cuda   # needs a GPU (random weights)
    python bench/policy_latency.py --presets paper --history 4 --dtypes bf16 --json lat.json
    python bench/policy_latency.py --presets small --history 4 --dtypes fp32 --actors dit:10 flow:2

The ``paper`` preset's pretrained parts are built at their sizes with random init (no download:
``bench/paper_train.py``'s ``random_init_overrides``); the latency is the same as with the weights.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import statistics
import sys
import time
from pathlib import Path

import torch

from stemvla import keys
from stemvla.policy import make_stemvla
from stemvla.synthetic import synthetic_batch

sys.path.insert(0, str(Path(__file__).resolve().parent))  # bench/ is not a package: its sibling script
from paper_train import random_init_overrides  # noqa: E402


def _autocast(device: str, dtype: str) -> contextlib.AbstractContextManager:
    if dtype == "fp32":
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.split(":")[0], dtype=torch.bfloat16)


def time_decisions(policy, batch, *, cached: bool, repeats: int, device: str, dtype: str) -> float:
    """Median wall time (ms) of one decision (batch of 1)."""
    encoder = policy.geometry_encoder
    hist = batch.get(keys.HISTORY_IMAGE)
    t = hist.shape[1]
    td = batch.exclude(keys.HISTORY_IMAGE) if cached else batch
    with torch.inference_mode(), _autocast(device, dtype):
        cache = encoder(hist[:, :-1]) if cached and t > 1 else None
        times = []
        for i in range(repeats + 2):
            start = time.perf_counter()
            step = td.clone(False)
            if cached:
                new = encoder(batch.get(keys.IMAGE)).unsqueeze(1)
                geometry = new if cache is None else torch.cat([cache, new], dim=1)
                step.set(keys.HISTORY_GEOMETRY, geometry)
            policy(step, seed=i)
            if device.startswith("cuda"):
                torch.cuda.synchronize()
            if i >= 2:  # warm-up
                times.append((time.perf_counter() - start) * 1e3)
    return statistics.median(times)


def parse_actor(spec: str) -> tuple[str, int]:
    """``"flow:2"`` -> ``("flow", 2)``; a bare kind keeps the preset's step count (0)."""
    kind, _, steps = spec.partition(":")
    if kind not in ("dit", "flow") or (steps and not steps.isdigit()):
        raise SystemExit(f"--actors: expected dit[:steps] or flow[:steps], got {spec!r}")
    return kind, int(steps or 0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--presets", nargs="+", default=["tiny", "small"])
    parser.add_argument("--history", nargs="+", type=int, default=[1, 4, 8])
    parser.add_argument("--dtypes", nargs="+", default=["fp32", "bf16"], choices=["fp32", "bf16"])
    parser.add_argument("--actors", nargs="+", default=["dit"], help="kind[:steps], e.g. dit:10 flow:2")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--json", default="", help="also write the rows to this JSON file")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    rows = []
    ratios = []
    for preset in args.presets:
        build_device = "meta" if preset == "paper" and args.device == "cpu" else None
        if build_device == "meta":
            print("paper preset: skipped on CPU (use --device cuda on a GPU machine)")
            continue
        for kind, steps in map(parse_actor, args.actors):
            torch.manual_seed(0)
            overrides = random_init_overrides(preset)
            if steps:
                overrides["actor.num_inference_steps"] = steps
            policy = make_stemvla(preset, actor=kind, history_len=max(args.history), **overrides)
            policy = policy.to(args.device).eval()
            actor = f"{kind}:{policy.config.actor.num_inference_steps}"
            for dtype in args.dtypes:
                per_t = {}
                for t in args.history:
                    batch = synthetic_batch(policy.config, batch_size=1, history_len=t).to(args.device)
                    timed = {
                        cached: time_decisions(
                            policy,
                            batch,
                            cached=cached,
                            repeats=args.repeats,
                            device=args.device,
                            dtype=dtype,
                        )
                        for cached in (False, True)
                    }
                    per_t[t] = timed[True]
                    rows.append((preset, actor, dtype, t, timed[False], timed[True]))
                lo, hi = min(args.history), max(args.history)
                ratios.append((preset, actor, dtype, lo, hi, per_t[hi] / per_t[lo]))

    if args.json:
        fields = ("preset", "actor", "dtype", "history", "recomputed_ms", "cached_ms")
        with open(args.json, "w") as f:
            json.dump({"device": args.device, "rows": [dict(zip(fields, r)) for r in rows]}, f, indent=1)
    print(f"\ndevice: {args.device}, threads: {torch.get_num_threads()}, batch 1, median of {args.repeats}\n")
    print("| preset | actor:steps | dtype | T | recomputed (ms) | cached (ms) | speed-up |")
    print("|---|---|---|---|---|---|---|")
    for preset, actor, dtype, t, rec, cac in rows:
        print(f"| {preset} | {actor} | {dtype} | {t} | {rec:.1f} | {cac:.1f} | {rec / cac:.2f}x |")
    if min(args.history) < max(args.history):
        print("\n| preset | actor:steps | dtype | cached latency(T=hi)/latency(T=lo) | target |")
        print("|---|---|---|---|---|")
        for preset, actor, dtype, lo, hi, r in ratios:
            verdict = "ok" if r <= 1.15 else "MISSED"
            print(f"| {preset} | {actor} | {dtype} | T={hi}/T={lo}: {r:.2f} | <= 1.15 {verdict} |")


if __name__ == "__main__":
    main()
