"""Tests for the DiT (epsilon) and flow-matching (velocity) behaviour-cloning losses."""

from __future__ import annotations

import argparse

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential

from stemvla import keys
from stemvla._checks import StemVLAInputError
from stemvla.modules.actors import DiTActor, FlowMatchingActor
from stemvla.objectives.action import DiffusionActionLoss, FlowMatchingActionLoss, hold_last_valid

D, Q, N, A = 8, 2, 4, 3
PAIRS = [(DiTActor, DiffusionActionLoss), (FlowMatchingActor, FlowMatchingActionLoss)]


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Tiny tensors: one intra-op thread is faster, and fair to the shared 2-core machine."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def make_actor(cls, **kw):
    torch.manual_seed(0)
    actor = cls(
        cond_dim=D, chunk_len=N, action_dim=A, num_cond_tokens=Q, hidden_dim=32, depth=1, num_heads=4, **kw
    )
    with torch.no_grad():  # leave the zero-initialised (adaLN-Zero) start, so the condition matters
        for p in actor.net.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return actor


def batch(b=4, pad=None):
    td = TensorDict(
        {keys.LATENT_ACTION: torch.randn(b, Q, D), keys.ACTION_CHUNK: torch.rand(b, N, A) * 2 - 1}, [b]
    )
    if pad is not None:
        td[keys.ACTION_IS_PAD] = pad
    return td


def gen(seed=0):
    return torch.Generator().manual_seed(seed)


@pytest.mark.parametrize("actor_cls,loss_cls", PAIRS)
class TestLossBasics:
    def test_output_and_grads(self, actor_cls, loss_cls):
        actor = make_actor(actor_cls)
        loss = loss_cls(actor)
        upstream = torch.nn.Linear(5, Q * D)
        td = batch(3)
        td[keys.LATENT_ACTION] = upstream(torch.randn(3, 5)).view(3, Q, D)
        out = loss(td)
        assert list(out.keys()) == ["loss_action"] and loss.out_keys == ["loss_action"]
        assert out["loss_action"].shape == () and torch.isfinite(out["loss_action"])
        out["loss_action"].backward()
        assert upstream.weight.grad is not None and upstream.weight.grad.abs().sum() > 0  # not detached
        assert actor.net.out.weight.grad.abs().sum() > 0
        assert {id(p) for p in loss.parameters()} == {id(p) for p in actor.parameters()}
        assert set(loss.in_keys) == {keys.ACTION_CHUNK, keys.LATENT_ACTION, keys.ACTION_IS_PAD}

    def test_compute_after_upstream_module(self, actor_cls, loss_cls):
        backbone = TensorDictModule(
            torch.nn.Sequential(torch.nn.Linear(6, Q * D), torch.nn.Unflatten(-1, (Q, D))),
            in_keys=["obs"],
            out_keys=[keys.LATENT_ACTION],
        )
        loss = loss_cls(make_actor(actor_cls))
        td = TensorDict({"obs": torch.randn(2, 3, 6), keys.ACTION_CHUNK: torch.zeros(2, 3, N, A)}, [2, 3])
        out = loss.compute(TensorDictSequential(backbone)(td))
        out["loss_action"].backward()
        assert backbone.module[0].weight.grad.abs().sum() > 0

    def test_seeded_and_repeated(self, actor_cls, loss_cls):
        loss = loss_cls(make_actor(actor_cls), repeated_diffusion_steps=4)
        td = batch(3)
        a = loss(td, generator=gen(1))["loss_action"]
        b = loss(td, generator=gen(1))["loss_action"]
        c = loss(td, generator=gen(2))["loss_action"]
        assert a == b and a != c
        assert loss_cls(make_actor(actor_cls), reduction="none")(td)["loss_action"].shape == (3, N, A)

    def test_unbatched(self, actor_cls, loss_cls):
        loss = loss_cls(make_actor(actor_cls))
        td = TensorDict({keys.LATENT_ACTION: torch.randn(Q, D), keys.ACTION_CHUNK: torch.zeros(N, A)}, [])
        assert loss(td)["loss_action"].shape == ()

    def test_pad_mask(self, actor_cls, loss_cls):
        loss = loss_cls(make_actor(actor_cls), repeated_diffusion_steps=2)
        pad = torch.tensor([[False] * 4, [False, False, True, True], [False, True, True, True], [False] * 4])
        td = batch(4, pad)
        base = loss(td, generator=gen())["loss_action"]
        perturbed = td.clone()
        perturbed[keys.ACTION_CHUNK][pad] += 100 * torch.randn(int(pad.sum()), A)
        torch.testing.assert_close(loss(perturbed, generator=gen())["loss_action"], base, rtol=0, atol=0)
        valid_changed = td.clone()
        valid_changed[keys.ACTION_CHUNK][1, 0] += 1.0
        assert loss(valid_changed, generator=gen())["loss_action"] != base
        # the mean runs over valid elements only: equals a manual masked mean of the elementwise loss
        none = loss_cls(make_actor(actor_cls), repeated_diffusion_steps=2, reduction="none")
        flat = none(td, generator=gen())["loss_action"]
        assert flat.shape == (int((~pad).sum()) * A,)
        torch.testing.assert_close(flat.mean(), base)
        # no mask entry -> no masking
        assert loss(td.exclude(keys.ACTION_IS_PAD), generator=gen())["loss_action"] != base
        # a fully padded batch gives 0 (not NaN)
        td[keys.ACTION_IS_PAD] = torch.ones_like(pad)
        assert loss(td, generator=gen())["loss_action"] == 0

    def test_set_keys(self, actor_cls, loss_cls):
        loss = loss_cls(make_actor(actor_cls))
        loss.set_keys(action="target", condition=("bb", "lat"), pad_mask="pad")
        assert set(loss.in_keys) == {"target", ("bb", "lat"), "pad"}
        td = TensorDict({"target": torch.zeros(2, N, A), ("bb", "lat"): torch.randn(2, Q, D)}, [2])
        assert torch.isfinite(loss(td)["loss_action"])
        loss.set_keys(action=None)
        assert loss.tensor_keys.action == keys.ACTION_CHUNK
        with pytest.raises(ValueError, match="not an accepted tensordict key"):
            loss.set_keys(foo="bar")
        custom = make_actor(actor_cls, keys={"condition": "cond"})
        assert loss_cls(custom).tensor_keys.condition == "cond"

    def test_bad_inputs(self, actor_cls, loss_cls):
        loss = loss_cls(make_actor(actor_cls))
        td = batch(2)
        with pytest.raises(StemVLAInputError, match=r"missing input key \('vla_action', 'chunk'\)"):
            loss(td.exclude(keys.ACTION_CHUNK))
        with pytest.raises(StemVLAInputError, match=r"missing input key \('latent', 'action'\)"):
            loss(td.exclude(keys.LATENT_ACTION))
        bad = td.clone()
        bad[keys.ACTION_CHUNK] = torch.zeros(2, N + 1, A)
        with pytest.raises(
            StemVLAInputError,
            match=r"\('vla_action', 'chunk'\) expected shape \[\.\.\., 4, 3\], got \[2, 5, 3\]",
        ):
            loss(bad)
        bad = td.clone()
        bad[keys.ACTION_CHUNK][0, 0, 0] = float("nan")
        with pytest.raises(StemVLAInputError, match=r"\('vla_action', 'chunk'\) has 1 non-finite"):
            loss(bad)
        bad = td.clone()
        bad[keys.ACTION_IS_PAD] = torch.zeros(2, N)
        with pytest.raises(StemVLAInputError, match=r"'action_is_pad' expected dtype torch.bool"):
            loss(bad)
        bad = TensorDict(
            {keys.LATENT_ACTION: torch.randn(3, Q, D), keys.ACTION_CHUNK: torch.zeros(2, N, A)}, []
        )
        with pytest.raises(StemVLAInputError, match=r"\('latent', 'action'\) has batch dims \[3\]"):
            loss(bad)
        with pytest.raises(TypeError, match="needs a"):
            other = FlowMatchingActor if actor_cls is DiTActor else DiTActor
            loss_cls(make_actor(other))


def test_flow_time_sampling():
    actor = make_actor(FlowMatchingActor)
    uniform = FlowMatchingActionLoss(actor).sample_time((200_000,), gen(0))
    assert torch.equal(uniform, torch.rand(200_000, generator=gen(0)))  # the default draws as before
    beta = FlowMatchingActionLoss(actor, time_sampling="beta", time_beta_alpha=1.5).sample_time(
        (200_000,), gen(0)
    )
    # 0.001 + 0.999 * Beta(1.5, 1): mean 0.001 + 0.999 * 0.6, P(t > 0.5) = 1 - 0.5 ** 1.5 (noisy end favoured)
    assert float(beta.mean()) == pytest.approx(0.001 + 0.999 * 0.6, abs=3e-3)
    assert float((beta > 0.5).float().mean()) == pytest.approx(1 - 0.5**1.5, abs=3e-3)
    assert float(beta.min()) >= 0.001 and float(beta.max()) <= 1.0
    with pytest.raises(ValueError, match="time_sampling must be one of \\('uniform', 'beta'\\), got 'logit'"):
        FlowMatchingActionLoss(actor, time_sampling="logit")
    with pytest.raises(ValueError, match="time_beta_alpha must be > 0, got 0"):
        FlowMatchingActionLoss(actor, time_sampling="beta", time_beta_alpha=0)


def test_hold_last_valid():
    c = torch.arange(8.0).view(2, 4, 1)
    pad = torch.tensor([[False, False, True, True], [True, True, True, True]])
    assert hold_last_valid(c, pad).flatten().tolist() == [0.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0]


# ------------------------------------------------------------------------------ training
B_TRAIN = 8


@pytest.fixture(scope="module")
def task():
    torch.manual_seed(0)
    cond = torch.randn(B_TRAIN, 1, D)
    w = torch.randn(D, N * 2) / D**0.5
    target = torch.tanh(1.5 * cond[:, 0] @ w).view(B_TRAIN, N, 2)  # a chunk that depends on the condition
    return TensorDict({keys.LATENT_ACTION: cond, keys.ACTION_CHUNK: target}, [B_TRAIN])


@pytest.mark.parametrize(
    "actor_cls,loss_cls,steps,loss_kw",
    [
        (DiTActor, DiffusionActionLoss, 150, {}),
        (FlowMatchingActor, FlowMatchingActionLoss, 100, {}),
        (FlowMatchingActor, FlowMatchingActionLoss, 100, {"time_sampling": "beta"}),
    ],
)
def test_training_fits(task, actor_cls, loss_cls, steps, loss_kw):
    torch.manual_seed(0)
    kw = {"clip_sample": 1.0} if actor_cls is DiTActor else {}
    actor = actor_cls(cond_dim=D, chunk_len=N, action_dim=2, num_cond_tokens=1, hidden_dim=64, depth=2, **kw)
    loss = loss_cls(actor, repeated_diffusion_steps=8, **loss_kw)
    opt = torch.optim.Adam(loss.parameters(), lr=3e-3)

    def evaluate():
        with torch.no_grad():
            return float(loss(task, generator=gen(123))["loss_action"])

    target = task[keys.ACTION_CHUNK]
    before = evaluate()
    err_before = float((actor(task.clone(), seed=0)[keys.ACTION_CHUNK] - target).pow(2).mean())
    for _ in range(steps):
        opt.zero_grad()
        loss(task)["loss_action"].backward()
        opt.step()
    after = evaluate()
    err_after = float((actor(task.clone(), seed=0)[keys.ACTION_CHUNK] - target).pow(2).mean())
    assert after < 0.3 * before, (before, after)
    # sampled chunks approach the condition-dependent targets (variance of targets ~0.5)
    assert err_after < 0.35 * float(target.var()) and err_after < err_before, (err_before, err_after)


if __name__ == "__main__":
    args, unknown = argparse.ArgumentParser().parse_known_args()
    pytest.main([__file__, "--capture", "no", "--exitfirst"] + unknown)
