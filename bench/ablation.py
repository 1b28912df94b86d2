"""The paper's ablation at small scale, one command: intact vs without 4D history vs without FSGWP,
each with the DiT and the flow-matching actor, same data and seed, success with 95% Wilson intervals.

Every variant is one ``offline_bc`` run (``<out_dir>/<variant>-<actor>/``) with the same preset and
overrides plus its ablation switch. A variant whose run already has ``summary.json`` is read, not
retrained; one that was interrupted continues from its latest checkpoint (``resume=true``, at most
``checkpoint_every`` steps lost), so an interrupted sweep continues where it stopped, and variants
run as separate processes (``--variants no_fsgwp`` in one, ``--variants no_history`` in another,
``threads=1`` each) can be tabled afterwards by one more call that finds every summary. The budget
is whatever the preset and overrides say (``optim.max_steps``, ``eval.num_episodes`` ...): on 2 CPU
cores the ``default`` preset takes ~45 min per variant with AMX, ~80-90 min without; ``quick``
minutes (a smoke table whose numbers mean nothing).

Example:
    python bench/ablation.py --preset quick                                  # smoke, minutes
    python bench/ablation.py --preset default optim.max_steps=800 eval.num_episodes=50
    python bench/ablation.py --preset paper --variants intact no_fsgwp --actors dit device=cuda
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from stemvla.configs.train import parse_overrides, train_config
from stemvla.recipes.common import LATEST, atomic_write_text, init_distributed, read_pointer
from stemvla.recipes.evaluate import wilson_interval
from stemvla.recipes.offline_bc import train

VARIANTS = {
    "intact": {},
    "no_history": {"model.use_history": "false"},
    "no_fsgwp": {"model.use_fsgwp": "false"},
}


def run_variant(preset: str, variant: str, actor: str, out_dir: Path, overrides: dict[str, str]) -> dict:
    """Train + evaluate one variant (or read its finished ``summary.json``)."""
    name = f"{variant}-{actor}"
    summary_path = out_dir / name / "summary.json"
    if summary_path.is_file():
        return json.loads(summary_path.read_text())
    started = read_pointer(out_dir / name, LATEST) is not None  # interrupted: continue, do not restart
    switches = {**VARIANTS[variant], "actor": actor, "out_dir": str(out_dir), "run_name": name}
    cfg = train_config(preset, **{**overrides, **switches, **({"resume": "true"} if started else {})})
    train(cfg, init_distributed(cfg.device))
    return json.loads(summary_path.read_text())


def provenance(summary: dict) -> tuple[str, str]:
    """Short data fingerprint and code commit of a run (``-`` where its summary predates them)."""
    data = (summary.get("data") or {}).get("fingerprint") or "-"
    code = summary.get("code") or {}
    commit = (code.get("commit") or "-")[:7] + ("+changes" if code.get("dirty") else "")
    return data[:8], commit


def table(rows: list[tuple[str, str, dict]]) -> str:
    lines = [
        "| variant | actor | success | 95% CI | episodes | final val loss | val action loss | data | code |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for variant, actor, summary in rows:
        ev = summary.get("eval") or {}
        k, n = ev.get("successes", 0), ev.get("episodes", 0)
        lo, hi = wilson_interval(k, n)
        val = summary.get("val") or {}
        val_text = " | ".join(f"{val[m]:.4f}" if m in val else "-" for m in ("loss", "loss_action"))
        rate = f"{100 * k / n:.1f}% | [{100 * lo:.1f}, {100 * hi:.1f}]" if n else "- | -"  # final_eval=false
        data, code = provenance(summary)
        lines.append(f"| {variant} | {actor} | {rate} | {n} | {val_text} | {data} | {code} |")
    fingerprints = {provenance(summary)[0] for _, _, summary in rows} - {"-"}
    if len(fingerprints) > 1:
        lines.append(f"\nWARNING: the variants were trained on different data ({sorted(fingerprints)}).")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="default")
    p.add_argument("--out-dir", default="runs/ablation")
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    p.add_argument("--actors", nargs="+", default=["dit", "flow"], choices=["dit", "flow"])
    args, rest = p.parse_known_args()
    overrides = parse_overrides(rest)
    out_dir = Path(args.out_dir).expanduser()
    rows = []
    for actor in args.actors:
        for variant in args.variants:
            rows.append((variant, actor, run_variant(args.preset, variant, actor, out_dir, overrides)))
    text = table(rows)
    first = rows[0][2].get("eval") or {}
    protocol = first.get("protocol", {})
    header = (
        f"Ablation, preset {args.preset} {' '.join(rest)}; {first.get('suite', '?')} tasks "
        f"{list(first.get('tasks', {}))}, replan every {protocol.get('replan_every')}, seed "
        f"{protocol.get('seed')}."
    )
    atomic_write_text(out_dir / "ablation.md", header + "\n\n" + text + "\n")
    print(header)
    print(text)


if __name__ == "__main__":
    main()
