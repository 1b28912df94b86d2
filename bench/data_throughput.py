"""Replay-buffer throughput: samples/s of history + chunk + future windows from the memmap frame store.

Builds a synthetic LIBERO-sized frame store (random 128x128 frames, two cameras; or ``--hdf5 DIR`` for
real files), then samples for a fixed time per configuration and prints a table. Target: >= 2000
samples/s with T=4 history, chunk 8, 128x128 on 2 cores.

Example:
    python bench/data_throughput.py                      # default table
    python bench/data_throughput.py --hdf5 datasets/libero_object --batch-sizes 64
"""

from __future__ import annotations

import argparse
import itertools
import tempfile
import time
from pathlib import Path

import torch
from tensordict import TensorDict

from stemvla import keys
from stemvla.data.augment import RandomShift
from stemvla.data.feature_cache import precompute_frame_features
from stemvla.data.frames import Episode, FrameTable
from stemvla.data.replay_buffer import make_replay_buffer
from stemvla.data.store import build_frame_store


def synthetic_table(episodes: int, length: int, size: int, seed: int = 0) -> FrameTable:
    g = torch.Generator().manual_seed(seed)
    out = []
    for e in range(episodes):
        n = length + int(torch.randint(-length // 4, length // 4 + 1, (), generator=g))
        frames = TensorDict(
            {
                keys.IMAGE: torch.randint(0, 256, (n, 3, size, size), dtype=torch.uint8, generator=g),
                keys.WRIST_IMAGE: torch.randint(0, 256, (n, 3, size, size), dtype=torch.uint8, generator=g),
                keys.STATE: torch.randn(n, 8, generator=g),
                keys.ACTION: torch.randn(n, 7, generator=g).clamp(-1, 1),
            },
            batch_size=[n],
        )
        out.append(Episode(frames, f"task {e % 10}", f"synthetic:{e}"))
    return FrameTable.from_episodes(out)


def measure(rb, seconds: float, warmup: int = 3) -> tuple[float, float]:
    """Return (samples/s, ms per batch) over ``seconds`` of back-to-back ``rb.sample()``."""
    for _ in range(warmup):
        rb.sample()
    n, start = 0, time.perf_counter()
    batch = 0
    while time.perf_counter() - start < seconds:
        batch = rb.sample().batch_size[0]
        n += 1
    elapsed = time.perf_counter() - start
    return n * batch / elapsed, 1e3 * elapsed / n


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "--hdf5", type=Path, default=None, help="LIBERO HDF5 file or directory (default: synthetic)"
    )
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--length", type=int, default=120, help="mean episode length (synthetic)")
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--history", type=int, default=4)
    p.add_argument("--chunk", type=int, default=8)
    p.add_argument("--batch-sizes", type=int, nargs="+", default=[32, 64, 256])
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--feature-shape", type=int, nargs=2, default=[64, 256], metavar=("P", "C"))
    p.add_argument(
        "--shifts", type=int, nargs="+", default=[0], help="random-shift pads in pixels (offline_bc uses 6)"
    )
    p.add_argument("--seconds", type=float, default=3.0)
    p.add_argument("--scratch", type=Path, default=None)
    args = p.parse_args()

    scratch = args.scratch or Path(tempfile.mkdtemp(prefix="stemvla-bench-"))
    t0 = time.perf_counter()
    source = args.hdf5 if args.hdf5 is not None else synthetic_table(args.episodes, args.length, args.size)
    t1 = time.perf_counter()
    store = build_frame_store(source, scratch / "store")
    t2 = time.perf_counter()
    P, C = args.feature_shape
    features = precompute_frame_features(  # a stand-in encoder: the cost measured here is the read path
        store,
        lambda x: torch.randn(x.shape[0], P, C),
        scratch / "features",
        batch_size=256,
        dtype=torch.float16,
        config={"bench": [P, C]},
        progress=False,
    )
    image_shape = tuple(store.column(keys.IMAGE).shape[1:])
    print(
        f"frames={store.num_frames} episodes={store.num_episodes} image={image_shape} "
        f"T={args.history} chunk={args.chunk}; load {t1 - t0:.1f}s, write store {t2 - t1:.1f}s; "
        f"torch {torch.__version__}, {torch.get_num_threads()} threads available"
    )
    header = f"| {'threads':>7} | {'batch':>5} | {'shift':>5} | {'features':>14} | {'samples/s':>9} | {'ms/batch':>8} | {'MB/s':>6} |"
    print(header)
    print("|" + "|".join("-" * (len(c)) for c in header.split("|")[1:-1]) + "|")
    frame_bytes = 3 * image_shape[1] * image_shape[2]
    for threads in args.threads:
        torch.set_num_threads(threads)
        for batch, shift, with_features in itertools.product(args.batch_sizes, args.shifts, (False, True)):
            rb = make_replay_buffer(
                store,
                batch_size=batch,
                history=args.history,
                chunk=args.chunk,
                seed=0,
                features=features if with_features else None,
                augment=RandomShift(shift, seed=0) if shift else None,
            )
            rate, ms = measure(rb, args.seconds)
            per_sample = (args.history + 3) * frame_bytes  # history + current + wrist + future
            if with_features:
                per_sample += (args.history + 1) * P * C * 2
            label = f"fp16 {P}x{C}" if with_features else "-"
            print(
                f"| {threads:>7} | {batch:>5} | {shift:>5} | {label:>14} | {rate:>9.0f} | {ms:>8.2f} | {rate * per_sample / 1e6:>6.0f} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
