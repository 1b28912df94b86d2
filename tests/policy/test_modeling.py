"""The assembled policy: composition, actor swap, ablations, frozen blocks, bad input."""

import pytest
import torch

from stemvla import keys
from stemvla._checks import StemVLAInputError
from stemvla.modules.actors import FlowMatchingActor
from stemvla.objectives.stemvla_loss import StemVLALoss, total_loss
from stemvla.policy import make_stemvla
from stemvla.synthetic import synthetic_batch


def _train(policy, steps: int, lr: float = 2e-3) -> tuple[float, float]:
    torch.manual_seed(0)
    loss_fn = StemVLALoss(policy)
    batch = synthetic_batch(policy.config, batch_size=4)
    opt = torch.optim.AdamW([p for p in loss_fn.parameters() if p.requires_grad], lr=lr)
    first = last = None
    losses = []
    for _ in range(steps):
        opt.zero_grad()
        full = loss_fn(batch)
        total = total_loss(full)
        total.backward()
        opt.step()
        losses.append(full["loss_action"].item())
    first = sum(losses[:5]) / 5
    last = sum(losses[-5:]) / 5
    return first, last


@pytest.mark.parametrize("actor", ["dit", "flow"])
def test_training_reduces_action_loss(actor):
    torch.manual_seed(0)
    policy = make_stemvla("tiny", actor=actor)
    first, last = _train(policy, steps=30)
    assert last < 0.6 * first, (first, last)


def test_swap_actor_in_one_line():
    policy = make_stemvla("tiny")
    cfg = policy.config
    flow_policy = policy.with_actor(
        FlowMatchingActor(
            cfg.hidden_size,
            cfg.chunk_size,
            cfg.action_dim,
            cfg.backbone.num_action_queries,
            hidden_dim=32,
            depth=1,
            num_heads=2,
        )
    )
    assert flow_policy.encoder is policy.encoder
    out = flow_policy(synthetic_batch(cfg, 2))
    assert out[keys.ACTION_CHUNK].shape == (2, cfg.chunk_size, cfg.action_dim)
    assert type(StemVLALoss(flow_policy).action_loss).__name__ == "FlowMatchingActionLoss"


def test_inference_path_runs_no_head():
    policy = make_stemvla("tiny")
    calls = []
    policy.geometry_head.register_forward_hook(lambda *a: calls.append("geo"))
    policy.image_head.register_forward_hook(lambda *a: calls.append("img"))
    td = synthetic_batch(policy.config, 2)
    policy(td)
    assert calls == []
    assert keys.PRED_FUTURE_GEOMETRY not in td.keys(include_nested=True)


def test_seeded_sampling_is_reproducible():
    policy = make_stemvla("tiny").eval()
    td = synthetic_batch(policy.config, 2)
    a = policy(td.clone(), seed=3)[keys.ACTION_CHUNK]
    b = policy(td.clone(), seed=3)[keys.ACTION_CHUNK]
    c = policy(td.clone(), seed=4)[keys.ACTION_CHUNK]
    torch.testing.assert_close(a, b)
    assert not torch.allclose(a, c)


@pytest.mark.parametrize(
    "switch, removed_keys, removed_losses",
    [
        ("use_history", [keys.HISTORY_IMAGE], []),
        ("use_fsgwp", [], ["loss_geometry"]),
        ("use_pixel_head", [], ["loss_image"]),
    ],
)
def test_ablation_switches(switch, removed_keys, removed_losses):
    full = make_stemvla("tiny")
    ablated = make_stemvla("tiny", **{switch: False})
    for k in removed_keys:
        assert k in full.in_keys and k not in ablated.in_keys
    batch = synthetic_batch(full.config, 2)
    full_losses = set(StemVLALoss(full)(batch).keys())
    abl_losses = set(StemVLALoss(ablated)(batch).keys())
    for name in removed_losses:
        assert name in full_losses and name not in abl_losses
    assert {k for k in full_losses - abl_losses if k.startswith("loss_")} == set(removed_losses)
    if switch == "use_history":
        work = ablated.encode(batch)
        full_work = full.encode(batch)
        n_hist = full_work[keys.TOKENS_HISTORY].shape[-2]
        assert keys.TOKENS_HISTORY not in work.keys(include_nested=True) and n_hist > 0


def test_frozen_blocks_get_no_gradient_and_stay_eval():
    policy = make_stemvla("tiny")
    policy.train()
    vggt = policy.geometry_encoder
    assert not vggt.training
    assert all(not p.requires_grad for p in vggt.parameters())
    loss = total_loss(StemVLALoss(policy)(synthetic_batch(policy.config, 2)))
    loss.backward()
    assert all(p.grad is None for p in vggt.parameters())
    assert policy.encoder.module[-1].net.action_queries.grad is not None


def test_state_and_action_normalization_round_trip():
    from stemvla.normalize import FieldStats, Normalizer

    policy = make_stemvla("tiny").eval()
    td = synthetic_batch(policy.config, 4)
    act = Normalizer(FieldStats.compute(td[keys.ACTION_CHUNK].reshape(-1, 7) * 3 + 5), mode="mean_std")
    st = Normalizer(FieldStats.compute(td[keys.STATE]), mode="mean_std")
    policy.set_normalizers(act, st)
    work = policy.forward_train(td)
    torch.testing.assert_close(work[keys.ACTION_CHUNK], act.normalize(td[keys.ACTION_CHUNK]))
    torch.testing.assert_close(work[keys.STATE], st.normalize(td[keys.STATE]))
    out = policy(td.clone(), seed=0)
    assert out[keys.ACTION_CHUNK].shape == td[keys.ACTION_CHUNK].shape


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda td: td.exclude(keys.STATE), r"missing input key .*'state'"),
        (lambda td: td.set(keys.IMAGE, torch.zeros(2, 3, 32, dtype=torch.uint8)), r"'image'.*expected shape"),
        (lambda td: td.set(keys.STATE, torch.zeros(2, 8, dtype=torch.int64)), r"'state'.*floating"),
        (lambda td: td.set(keys.STATE, torch.full((2, 8), float("nan"))), r"'state'.*non-finite"),
    ],
)
def test_bad_input_names_the_key(mutate, match):
    policy = make_stemvla("tiny")
    with pytest.raises(StemVLAInputError, match=match):
        policy(mutate(synthetic_batch(policy.config, 2)))


def test_paper_preset_builds_on_meta():
    policy = make_stemvla("paper", device="meta")
    counts = policy.parameter_counts()
    assert counts["backbone"][0] > 250e6
    assert counts["history_encoder"][1] > 900e6  # frozen VGGT-1B aggregator


@pytest.mark.slow  # compiling the five encoder nets takes ~1 min on 2 cores
def test_compile_nets_covers_every_trainable_parameter_and_keeps_the_state_dict():
    torch.manual_seed(0)
    policy = make_stemvla("tiny")
    in_nets = {id(p) for net in policy.tensor_nets() for p in net.parameters()}
    missed = [n for n, p in policy.named_parameters() if p.requires_grad and id(p) not in in_nets]
    assert missed == []  # nothing that trains is left out of compilation
    td = synthetic_batch(policy.config, batch_size=2)
    with torch.no_grad():
        eager = policy.encode(td.clone()).get(keys.LATENT_ACTION)
    names = list(policy.state_dict())
    policy.compile_nets()
    assert list(policy.state_dict()) == names  # in-place compile: checkpoints load either way
    with torch.no_grad():
        compiled = policy.encode(td.clone()).get(keys.LATENT_ACTION)
    torch.testing.assert_close(compiled, eager, rtol=1e-4, atol=1e-5)
