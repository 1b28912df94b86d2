"""How hard each loss term pulls on each block of a trained run: gradient norms per term and block.

For each run, rebuilds the run's validation split (as ``bench/action_error.py`` does), builds the
run's own training objective (``stemvla.training.bc_step.make_loss_module``: its loss weights,
noise draws and flow time distribution) and, for every batch, takes the gradient of each weighted
``loss_*`` term on its own. For every block of the policy (the encoder's modules by class, the
action head, the FSGWP head, the pixel head) the table gives the L2 norm of each term's gradient,
averaged over the batches, the cosine between the action term's and the geometry term's gradients,
and the share of the block's weights whose FSGWP gradient is larger in magnitude than their action
gradient.

Why a table of this: AdamW scales each parameter's step by its own gradient history, so what
decides how much a small loss term shapes a block that several terms share (the GPT-2 backbone)
is its share of that block's gradient, weight by weight, not the size of its loss value. The loss values alone
(FSGWP about 1e-4 weighted against 0.07-0.14 for the action term in the default run) do not say.
The action term's noise draws are seeded per batch, so two runs see the same draws.

Example:
    python bench/loss_gradients.py runs/ablation/intact-dit-seed1 runs/ablation/intact-flow-seed1
    python bench/loss_gradients.py runs/my-run --batches 2 --batch-size 32
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F

from stemvla.configs.train import TrainConfig
from stemvla.training import configure_threads, read_checkpoint_config
from stemvla.training.bc_step import make_loss_module

sys.path.insert(0, str(Path(__file__).resolve().parent))
from action_error import validation_batches  # noqa: E402  (a sibling bench script)

TERMS = ("loss_action", "loss_geometry", "loss_image")


def policy_blocks(policy: torch.nn.Module) -> dict[str, list[torch.nn.Parameter]]:
    """Trainable parameters of ``policy`` grouped by block: each encoder module by its class name (its
    learned query tokens, parameters named ``*_queries``, as rows of their own), then ``actor``,
    ``geometry_head``, ``image_head`` (the ones it has).

    Example:
        >>> from stemvla import make_stemvla
        >>> list(policy_blocks(make_stemvla("tiny")))[3:]
        ['ImageEncoder', 'StemBackbone', 'StemBackbone.geometry_queries', 'StemBackbone.action_queries', 'actor', 'geometry_head', 'image_head']
    """
    blocks: dict[str, list[torch.nn.Parameter]] = {}
    for module in policy.encoder:
        name = type(module).__name__
        blocks[name] = []
        for param_name, p in module.named_parameters():
            if not p.requires_grad:
                continue
            leaf = param_name.rsplit(".", 1)[-1]
            if leaf.endswith("_queries"):  # learned query tokens get their own row (few weights, one role)
                blocks[f"{name}.{leaf}"] = [p]
            else:
                blocks[name].append(p)
    for name in ("actor", "geometry_head", "image_head"):
        module = getattr(policy, name, None)
        if module is not None:
            blocks[name] = [p for p in module.parameters() if p.requires_grad]
    return {name: params for name, params in blocks.items() if params}


def _flat(grads: tuple[torch.Tensor | None, ...], params: list[torch.nn.Parameter]) -> torch.Tensor:
    return torch.cat(
        [(torch.zeros_like(p) if g is None else g).reshape(-1) for g, p in zip(grads, params, strict=True)]
    )


def term_gradients(loss_module: Any, policy: torch.nn.Module, batches: list) -> dict[str, dict[str, float]]:
    """``{block: {"<term>": mean grad norm, ..., "cos_action_geometry": mean cosine, "geometry_larger":
    share of weights with |FSGWP grad| > |action grad|}}``, means over ``batches``.

    A term the objective does not have (a run without FSGWP) is absent from every row.

    Example:
        >>> from stemvla import make_stemvla
        >>> from stemvla.objectives import StemVLALoss
        >>> from stemvla.synthetic import synthetic_batch
        >>> policy = make_stemvla("tiny")
        >>> rows = term_gradients(StemVLALoss(policy), policy, [synthetic_batch(policy.config, 2)])
        >>> rows["actor"]["loss_geometry"], rows["geometry_head"]["loss_action"]
        (0.0, 0.0)
    """
    blocks = policy_blocks(policy)
    params = [p for block in blocks.values() for p in block]
    sums: dict[str, defaultdict[str, float]] = {name: defaultdict(float) for name in blocks}
    for seed, batch in enumerate(batches):
        torch.manual_seed(seed)  # the action term's time and noise draws
        losses = loss_module(batch.clone())
        terms = [t for t in TERMS if t in losses.keys()]
        grads = {  # one backward pass per term, over every block at once
            t: torch.autograd.grad(losses[t], params, retain_graph=True, allow_unused=True) for t in terms
        }
        start = 0
        for name, block in blocks.items():
            flat = {t: _flat(grads[t][start : start + len(block)], block) for t in terms}
            start += len(block)
            row = sums[name]
            for t in terms:
                row[t] += float(flat[t].norm())
            if "loss_geometry" in flat:
                a, g = flat["loss_action"], flat["loss_geometry"]
                row["cos_action_geometry"] += float(F.cosine_similarity(a, g, dim=0))  # 0 if either is 0
                row["geometry_larger"] += float((g.abs() > a.abs()).float().mean())  # Adam: weight by weight
    return {name: {k: v / len(batches) for k, v in row.items()} for name, row in sums.items()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", help="run or checkpoint directories of offline_bc")
    p.add_argument("--batches", type=int, default=4)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: the recipe's choice)")
    args = p.parse_args()
    configure_threads(args.threads)
    header = (
        "| run | block | grad norm, action | grad norm, geometry (FSGWP) | grad norm, pixel "
        "| geometry / action | cos(action, geometry) | weights with geometry grad > action grad |"
    )
    lines = [header, "|---" * header.count(" | ") + "|---|"]
    for run in args.runs:
        policy, batches, checkpoint = validation_batches(
            run, num_batches=args.batches, batch_size=args.batch_size
        )
        cfg = TrainConfig.from_dict(read_checkpoint_config(checkpoint)["train"])
        loss_module = make_loss_module(policy, cfg)
        print(f"{run}: {checkpoint}, {len(batches)} x {args.batch_size} validation frames", flush=True)
        for block, row in term_gradients(loss_module, policy, batches).items():
            action, geometry = row.get("loss_action", 0.0), row.get("loss_geometry")
            cells = [
                f"{action:.3g}",
                "-" if geometry is None else f"{geometry:.3g}",
                "-" if "loss_image" not in row else f"{row['loss_image']:.3g}",
                "-" if geometry is None or action == 0 else f"{geometry / action:.3g}",
                "-" if "cos_action_geometry" not in row else f"{row['cos_action_geometry']:+.3f}",
                "-" if "geometry_larger" not in row else f"{100 * row['geometry_larger']:.1f}%",
            ]
            lines.append(f"| {run} | {block} | " + " | ".join(cells) + " |")
            print(lines[-1], flush=True)
    print("\n" + "\n".join(lines))


if __name__ == "__main__":
    main()
