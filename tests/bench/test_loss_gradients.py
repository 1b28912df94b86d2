"""``bench/loss_gradients.py``: each weighted loss term's gradient norm per block of the policy."""

import sys
from pathlib import Path

import pytest
import torch

from stemvla import make_stemvla
from stemvla.objectives import StemVLALoss
from stemvla.synthetic import synthetic_batch
from tests._actors import condition_sensitive
from tests.bench._load import load_bench
from tests.bench._runs import train_flow_run


@pytest.fixture(scope="module")
def flow_run(tmp_path_factory) -> Path:
    return train_flow_run(tmp_path_factory.mktemp("loss_gradients"), "flow")


def test_each_term_reaches_only_the_blocks_it_flows_through_with_its_weight() -> None:
    bench = load_bench("loss_gradients")
    # adaLN-zero: an untrained action head passes no gradient back to its condition; re-drawn, it does
    policy = condition_sensitive(make_stemvla("tiny"))
    batches = [synthetic_batch(policy.config, 2, seed=k) for k in range(2)]
    rows = bench.term_gradients(StemVLALoss(policy), policy, batches)
    assert rows["actor"]["loss_geometry"] == 0.0 and rows["actor"]["loss_image"] == 0.0
    assert rows["geometry_head"]["loss_action"] == 0.0 and rows["image_head"]["loss_geometry"] == 0.0
    backbone = rows["StemBackbone"]
    assert all(backbone[t] > 0 for t in bench.TERMS) and -1.0 <= backbone["cos_action_geometry"] <= 1.0
    assert rows["actor"]["geometry_larger"] == 0.0 and rows["geometry_head"]["geometry_larger"] > 0.9
    assert 0.0 < backbone["geometry_larger"] < 1.0
    # the norms are those of the weighted terms, as the optimiser sees them: doubling the FSGWP weight
    # doubles its gradient and leaves the action term's alone (the action term's draws are seeded)
    doubled = bench.term_gradients(StemVLALoss(policy, geometry_coeff=0.2), policy, batches)["StemBackbone"]
    assert doubled["loss_geometry"] == pytest.approx(2 * backbone["loss_geometry"], rel=1e-5)
    assert doubled["loss_action"] == pytest.approx(backbone["loss_action"], rel=1e-6)
    # by hand, one batch: the actor's action-term gradient norm
    torch.manual_seed(0)
    losses = StemVLALoss(policy)(batches[0].clone())
    params = [p for p in policy.actor.parameters() if p.requires_grad]
    grads = torch.autograd.grad(losses["loss_action"], params, retain_graph=True, allow_unused=True)
    norm = torch.cat([g.reshape(-1) for g in grads if g is not None]).norm()
    one = bench.term_gradients(StemVLALoss(policy), policy, batches[:1])
    assert one["actor"]["loss_action"] == pytest.approx(float(norm), rel=1e-5)
    # by hand, the same batch: the backbone's cosine and the share of weights where FSGWP is larger
    backbone_params = bench.policy_blocks(policy)["StemBackbone"]
    action, geometry = (
        torch.cat([g.reshape(-1) for g in torch.autograd.grad(losses[t], backbone_params, retain_graph=True)])
        for t in ("loss_action", "loss_geometry")
    )
    cos = float(action @ geometry / (action.norm() * geometry.norm()))
    assert one["StemBackbone"]["cos_action_geometry"] == pytest.approx(cos, rel=1e-4, abs=1e-6)
    share = float((geometry.abs() > action.abs()).float().mean())
    assert one["StemBackbone"]["geometry_larger"] == pytest.approx(share)


def test_main_prints_a_row_per_block_of_the_run(flow_run: Path, monkeypatch, capsys) -> None:
    bench = load_bench("loss_gradients")
    argv = ["loss_gradients.py", str(flow_run), "--batches", "1", "--batch-size", "4"]
    monkeypatch.setattr(sys, "argv", argv)
    bench.main()
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith(f"| {flow_run} ")]
    blocks = [row.split(" | ")[1] for row in rows]
    assert blocks[: len(blocks) // 2] == blocks[len(blocks) // 2 :]  # streamed, then the table
    assert {"StemBackbone", "actor", "geometry_head"} <= set(blocks)
    actor_row = next(row for row in rows if row.split(" | ")[1] == "actor").split(" | ")
    assert float(actor_row[2]) > 0 and float(actor_row[3]) == 0.0  # FSGWP does not reach the action head
