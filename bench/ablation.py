"""The paper's ablation at small scale, one command: intact vs without 4D history vs without FSGWP,
each with the DiT and the flow-matching actor, same data and seed, success with 95% Wilson intervals.

Every variant is one ``offline_bc`` run per seed (``<out_dir>/<variant>-<actor>/`` for seed 0,
``<variant>-<actor>-seed<k>/`` for the others) with the same preset and overrides plus its ablation
switch. ``--seeds 0 1 2`` trains each variant once per seed (the training seed: weights, the random
frozen encoder, batches and the train/val split; the evaluation's init states and seed stay fixed)
and adds a pooled row per variant; the pooled interval treats every episode as independent, so it
is narrower than the spread between seeds, which the per-seed rows show. A run that already has
``summary.json`` is read, not retrained; one that was interrupted continues from its latest
checkpoint (``resume=true``, at most ``checkpoint_every`` steps lost), so an interrupted sweep
continues where it stopped, and variants run as separate processes (``--variants no_fsgwp`` in
one, ``--variants no_history`` in another, ``threads=1`` each) can be tabled afterwards by one more
call that finds every summary (``--table-only`` trains nothing). ``--eval-dir NAME`` tables a
separate evaluation of a run where it has one (``python -m stemvla.recipes.evaluate <run>
actor.num_inference_steps=2 out_dir=<run>/NAME`` writes ``<run>/NAME/results.json``) instead of the
evaluation at the end of its training, and says which rows it took from there. The budget
is whatever the preset and overrides say (``optim.max_steps``, ``eval.num_episodes`` ...): on 2 CPU
cores the ``default`` preset takes ~45 min per variant with AMX, ~80-90 min without; ``quick``
minutes (a smoke table whose numbers mean nothing).

Example:
    python bench/ablation.py --preset quick                                  # smoke, minutes
    python bench/ablation.py --preset default optim.max_steps=800 eval.num_episodes=50
    python bench/ablation.py --preset paper --variants intact no_fsgwp --actors dit device=cuda
    python bench/ablation.py --preset default --actors flow --variants intact no_history --seeds 0 1
    python bench/ablation.py --out-dir runs/ablation --table-only            # finished runs only
    python bench/ablation.py --out-dir runs/ablation --actors flow --table-only --eval-dir eval-k2
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from stemvla.configs.train import parse_overrides, train_config
from stemvla.evaluation import wilson_interval
from stemvla.recipes.offline_bc import train
from stemvla.training import LATEST, atomic_write_text, init_distributed, read_pointer

VARIANTS = {
    "intact": {},
    "no_history": {"model.use_history": "false"},
    "no_fsgwp": {"model.use_fsgwp": "false"},
}


def run_name(variant: str, actor: str, seed: int = 0) -> str:
    """The run directory's name: seed 0 keeps the name of a one-seed sweep, so it is found again.

    Example:
        >>> run_name("intact", "flow"), run_name("no_history", "dit", seed=2)
        ('intact-flow', 'no_history-dit-seed2')
    """
    return f"{variant}-{actor}" + (f"-seed{seed}" if seed else "")


def run_variant(
    preset: str, variant: str, actor: str, out_dir: Path, overrides: dict[str, str], seed: int = 0
) -> dict:
    """Train + evaluate one variant with one training seed (or read its finished ``summary.json``)."""
    name = run_name(variant, actor, seed)
    summary_path = out_dir / name / "summary.json"
    if summary_path.is_file():
        return json.loads(summary_path.read_text())
    started = read_pointer(out_dir / name, LATEST) is not None  # interrupted: continue, do not restart
    switches = {
        **VARIANTS[variant],
        "actor": actor,
        "seed": str(seed),
        "out_dir": str(out_dir),
        "run_name": name,
    }
    cfg = train_config(preset, **{**overrides, **switches, **({"resume": "true"} if started else {})})
    train(cfg, init_distributed(cfg.device))
    return json.loads(summary_path.read_text())


def provenance(summary: dict) -> tuple[str, str]:
    """Short data fingerprint and code commit of a run (``-`` where its summary predates them)."""
    data = (summary.get("data") or {}).get("fingerprint") or "-"
    code = summary.get("code") or {}
    commit = (code.get("commit") or "-")[:7] + ("+changes" if code.get("dirty") else "")
    return data[:8], commit


def run_settings(run: Path, summary: dict) -> tuple[int | None, int | None]:
    """Training seed and the actor's integration/denoising steps at evaluation of one run.

    The steps come from the evaluation's record (``eval.actor``), else from the run's config (a summary
    older than that record was evaluated with the trained setting); ``None`` where neither says.
    """
    path = run / "config.json"
    config = json.loads(path.read_text()) if path.is_file() else {}
    seed = (config.get("train") or {}).get("seed")
    steps = ((summary.get("eval") or {}).get("actor") or {}).get("num_inference_steps")
    if steps is None:
        steps = ((config.get("model") or {}).get("actor") or {}).get("num_inference_steps")
    return seed, steps


def with_evaluation(run: Path, summary: dict, eval_dir: str | None) -> tuple[dict, bool]:
    """The run's summary with its evaluation replaced by ``<run>/<eval_dir>/results.json`` where that
    exists (a separate ``stemvla.recipes.evaluate`` of the run's checkpoint); ``True`` if replaced.

    Raises ``ValueError`` if that evaluation was of another run's checkpoint.
    """
    path = run / eval_dir / "results.json" if eval_dir else None
    if path is None or not path.is_file():
        return summary, False
    results = json.loads(path.read_text())
    checkpoint = Path(results.get("checkpoint") or "")
    if checkpoint.name and checkpoint.parent.parent.name != run.name:
        raise ValueError(f"{path}: evaluated checkpoint {checkpoint}, not one of run {run.name}")
    return {**summary, "eval": results}, True


def _rate(k: int, n: int) -> str:
    lo, hi = wilson_interval(k, n)
    return f"{100 * k / n:.1f}% | [{100 * lo:.1f}, {100 * hi:.1f}]" if n else "- | -"  # final_eval=false


def table(rows: list[tuple[str, str, Path, dict]]) -> str:
    """Markdown table, one row per run ``(variant, actor, run_dir, summary)``, plus a pooled row for
    each variant and actor trained with more than one seed."""
    lines = [
        "| variant | actor | seed | steps | success | 95% CI | episodes | final val loss | val action loss "
        "| data | code |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    pooled: dict[tuple[str, str], list[tuple[int, int]]] = {}
    steps_by_actor: dict[str, set] = {}
    for variant, actor, run, summary in rows:
        ev = summary.get("eval") or {}
        k, n = ev.get("successes", 0), ev.get("episodes", 0)
        seed, steps = run_settings(run, summary)
        pooled.setdefault((variant, actor), []).append((k, n))
        steps_by_actor.setdefault(actor, set()).add(steps)
        val = summary.get("val") or {}
        val_text = " | ".join(f"{val[m]:.4f}" if m in val else "-" for m in ("loss", "loss_action"))
        data, code = provenance(summary)
        cells = f"{'-' if seed is None else seed} | {'-' if steps is None else steps}"
        lines.append(
            f"| {variant} | {actor} | {cells} | {_rate(k, n)} | {n} | {val_text} | {data} | {code} |"
        )
    for (variant, actor), counts in pooled.items():
        if len(counts) > 1:
            k, n = sum(c[0] for c in counts), sum(c[1] for c in counts)
            lines.append(f"| {variant} | {actor} | pooled ({len(counts)}) | | {_rate(k, n)} | {n} | | | | |")
    fingerprints = {provenance(summary)[0] for *_, summary in rows} - {"-"}
    if len(fingerprints) > 1:
        lines.append(f"\nWARNING: the variants were trained on different data ({sorted(fingerprints)}).")
    for actor, steps in steps_by_actor.items():
        if len(steps) > 1:
            shown = sorted(str(s) for s in steps)
            lines.append(f"\nWARNING: the {actor} rows were evaluated with different steps ({shown}).")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="default")
    p.add_argument("--out-dir", default="runs/ablation")
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    p.add_argument("--actors", nargs="+", default=["dit", "flow"], choices=["dit", "flow"])
    p.add_argument("--seeds", nargs="+", type=int, default=None, help="training seeds (default: 0)")
    p.add_argument("--table-only", action="store_true", help="table the finished runs, train nothing")
    p.add_argument("--eval-dir", default=None, help="use <run>/EVAL_DIR/results.json where a run has one")
    args, rest = p.parse_known_args()
    overrides = parse_overrides(rest)
    if "seed" in overrides:
        if args.seeds is not None:
            p.error(f"seed={overrides['seed']} and --seeds {args.seeds}: give the training seeds once")
        args.seeds = [int(overrides.pop("seed"))]
    out_dir = Path(args.out_dir).expanduser()
    rows, separate = [], []
    for actor in args.actors:
        for variant in args.variants:
            for seed in args.seeds or [0]:
                run = out_dir / run_name(variant, actor, seed)
                if args.table_only and not (run / "summary.json").is_file():
                    print(f"{run}: no summary.json (not run or not finished), left out of the table")
                    continue
                summary = run_variant(args.preset, variant, actor, out_dir, overrides, seed=seed)
                try:
                    summary, replaced = with_evaluation(run, summary, args.eval_dir)
                except ValueError as err:
                    p.error(str(err))
                if replaced:
                    separate.append(run.name)
                rows.append((variant, actor, run, summary))
    if not rows:
        p.error(f"{out_dir}: no finished run of {args.variants} x {args.actors} x seeds {args.seeds or [0]}")
    text = table(rows)
    if separate:
        text += f"\n\nRows {separate}: the separate evaluation in <run>/{args.eval_dir}/results.json."
    first = rows[0][3].get("eval") or {}
    protocol = first.get("protocol", {})
    header = (
        f"Ablation, preset {args.preset} {' '.join(rest)}; {first.get('suite', '?')} tasks "
        f"{list(first.get('tasks', {}))}, replan every {protocol.get('replan_every')}, evaluation seed "
        f"{protocol.get('seed')}."
    )
    atomic_write_text(out_dir / "ablation.md", header + "\n\n" + text + "\n")
    print(header)
    print(text)


if __name__ == "__main__":
    main()
