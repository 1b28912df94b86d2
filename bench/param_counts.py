"""Parameter counts (trainable / frozen) per block for every preset, as a markdown table.

The ``paper`` preset is built on the meta device, so it needs no memory and no weights.

Usage:
    python bench/param_counts.py
"""

from __future__ import annotations

from stemvla.policy import make_stemvla

BLOCKS = [
    "history_encoder",
    "image_encoder",
    "text_encoder",
    "state_encoder",
    "backbone",
    "fsgwp",
    "pixel_head",
    "actor",
]


def _fmt(n: int) -> str:
    return f"{n / 1e6:.2f}M" if n >= 1e5 else f"{n / 1e3:.1f}K"


def main() -> None:
    counts = {p: make_stemvla(p, device="meta").parameter_counts() for p in ("tiny", "small", "paper")}
    print("| block | tiny (trainable / frozen) | small (trainable / frozen) | paper (trainable / frozen) |")
    print("|---|---|---|---|")
    for block in BLOCKS:
        cells = [f"{_fmt(c[block][0])} / {_fmt(c[block][1])}" for c in counts.values()]
        print(f"| {block} | " + " | ".join(cells) + " |")
    totals = [(sum(v[0] for v in c.values()), sum(v[1] for v in c.values())) for c in counts.values()]
    print("| **total** | " + " | ".join(f"{_fmt(t)} / {_fmt(f)}" for t, f in totals) + " |")


if __name__ == "__main__":
    main()
