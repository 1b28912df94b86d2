"""Tests for the DiT and flow-matching action heads (shapes, seeding, RL chains, input checks)."""

from __future__ import annotations

import argparse

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential

from stemvla import keys
from stemvla._checks import StemVLAInputError
from stemvla.modules.actors import ActorKeys, DiTActor, FlowMatchingActor
from stemvla.modules.noise_schedule import ddim_coefficients, ddim_timesteps, flow_sde_sigma, flow_time_grid

D, Q, N, A = 16, 3, 4, 7
K = 10
TINY = dict(hidden_dim=32, depth=2, num_heads=4)
ACTORS = [DiTActor, FlowMatchingActor]


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Tiny tensors: one intra-op thread is faster, and fair to the shared 2-core machine."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def make(cls, **kw):
    torch.manual_seed(0)
    actor = cls(cond_dim=D, chunk_len=N, action_dim=A, num_cond_tokens=Q, **TINY, **kw)
    # the output layers are zero-initialised: perturb them so that the net is not trivially zero
    with torch.no_grad():
        for p in actor.net.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return actor


def cond_td(batch=(2,)):
    return TensorDict({keys.LATENT_ACTION: torch.randn(*batch, Q, D)}, batch_size=list(batch))


@pytest.mark.parametrize("cls", ACTORS)
class TestActorShapes:
    @pytest.mark.parametrize("batch", [(), (2,), (2, 3)])
    def test_chunk_shape(self, cls, batch):
        actor = make(cls)
        td = actor(cond_td(batch), seed=0)
        chunk = td[keys.ACTION_CHUNK]
        assert chunk.shape == (*batch, N, A) and torch.isfinite(chunk).all()
        assert actor.in_keys == [keys.LATENT_ACTION] and actor.out_keys == [keys.ACTION_CHUNK]
        assert keys.ACTION_CHAIN not in td.keys(True)

    @pytest.mark.parametrize("batch", [(), (2,), (2, 3)])
    def test_chain_shapes(self, cls, batch):
        actor = make(cls, return_chain=True)
        td = actor(cond_td(batch), seed=0)
        chain, lp, noise = td[keys.ACTION_CHAIN], td[keys.ACTION_CHAIN_LOG_PROB], td[keys.ACTION_NOISE]
        assert chain.shape == (*batch, K + 1, N, A)
        assert lp.shape == (*batch, K, N) and torch.isfinite(lp).all()
        assert torch.equal(chain[..., 0, :, :], noise)
        assert torch.equal(chain[..., -1, :, :], td[keys.ACTION_CHUNK])
        assert set(actor.out_keys) == {
            keys.ACTION_CHUNK,
            keys.ACTION_CHAIN,
            keys.ACTION_CHAIN_LOG_PROB,
            keys.ACTION_NOISE,
        }

    def test_seeded(self, cls):
        for kw in ({}, {"return_chain": True}):
            actor = make(cls, **kw)
            td = cond_td((3,))
            a = actor(td.clone(), seed=7)[keys.ACTION_CHUNK]
            b = actor(td.clone(), seed=7)[keys.ACTION_CHUNK]
            c = actor(td.clone(), seed=8)[keys.ACTION_CHUNK]
            g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
            d = actor(td.clone(), generator=g1)[keys.ACTION_CHUNK]
            e = actor(td.clone(), generator=g2)[keys.ACTION_CHUNK]
            assert torch.equal(a, b) and torch.equal(d, e)
            assert not torch.allclose(a, c)

    def test_fixed_noise_deterministic(self, cls):
        actor = make(cls)
        cond = torch.randn(2, Q, D)
        noise = torch.randn(2, N, A)
        a = actor.sample(cond, noise=noise, seed=0)["chunk"]
        b = actor.sample(cond, noise=noise, seed=1)["chunk"]
        assert torch.equal(a, b)  # eta=0 DDIM / Euler: x_K determines the chunk

    def test_custom_keys_and_versions(self, cls):
        actor = make(cls, keys={"condition": "cond", "chunk": ("out", "chunk")})
        td = TensorDict({"cond": torch.randn(2, Q, D)}, [2])
        assert actor(td, seed=0)["out", "chunk"].shape == (2, N, A)
        rl = actor.get_new_version(return_chain=True, min_std=0.2)
        assert rl.net is actor.net and rl.min_std == 0.2 and actor.min_std == 0.1
        assert len(rl.out_keys) == 4 and len(actor.out_keys) == 1
        rl.set_keys(chain="my_chain")
        assert "my_chain" in rl.out_keys and actor.keys.chain == keys.ACTION_CHAIN
        with pytest.raises(ValueError, match="not an actor key"):
            actor.set_keys(foo="bar")
        with pytest.raises(ValueError, match="unknown settings"):
            actor.get_new_version(depth=3)
        assert isinstance(ActorKeys().condition, tuple)

    def test_sequential_with_upstream(self, cls):
        actor = make(cls)
        up = TensorDictModule(
            lambda x: x.view(*x.shape[:-1], Q, D), in_keys=["obs"], out_keys=[keys.LATENT_ACTION]
        )
        seq = TensorDictSequential(up, actor)
        out = seq(TensorDict({"obs": torch.randn(5, Q * D)}, [5]))
        assert out[keys.ACTION_CHUNK].shape == (5, N, A)


@pytest.mark.parametrize(
    "cls,kw",
    [
        (DiTActor, {}),
        (DiTActor, {"eta": 1.0}),
        (DiTActor, {"clip_sample": 1.0, "noise_clip": 3.0}),
        (FlowMatchingActor, {}),
        (FlowMatchingActor, {"noise_method": "sde"}),
    ],
)
class TestChainLogProb:
    def test_matches_sampling(self, cls, kw):
        actor = make(cls, return_chain=True, **kw)
        td = actor(cond_td((2, 3)), seed=0)
        cond, chain, lp = td[keys.LATENT_ACTION], td[keys.ACTION_CHAIN], td[keys.ACTION_CHAIN_LOG_PROB]
        new = actor.chain_log_prob(cond, chain)
        torch.testing.assert_close(new, lp, atol=1e-4, rtol=1e-5)
        ratio = (new.sum(-1) - lp.sum(-1)).exp()
        torch.testing.assert_close(ratio, torch.ones_like(ratio), atol=1e-4, rtol=0)
        torch.testing.assert_close(actor.log_prob(td), lp, atol=1e-4, rtol=1e-5)
        last3 = actor.chain_log_prob(cond, chain, steps=slice(-3, None))
        torch.testing.assert_close(last3, lp[..., -3:, :], atol=1e-4, rtol=1e-5)
        picked = actor.chain_log_prob(cond, chain, steps=[0, 9])
        torch.testing.assert_close(picked, lp[..., [0, 9], :], atol=1e-4, rtol=1e-5)

    def test_std_floor(self, cls, kw):
        actor = make(cls, return_chain=True, **kw)
        td = actor(cond_td((4,)), seed=0)
        dist = actor.chain_dist(td[keys.LATENT_ACTION], td[keys.ACTION_CHAIN])
        assert dist.scale.shape == (4, K, N, A)
        assert (dist.scale >= actor.min_std - 1e-7).all()
        higher = actor.get_new_version(min_std=0.3)
        assert (higher.chain_dist(td[keys.LATENT_ACTION], td[keys.ACTION_CHAIN]).scale >= 0.3 - 1e-7).all()

    def test_differentiable(self, cls, kw):
        actor = make(cls, return_chain=True, **kw)
        td = actor(cond_td((2,)), seed=0)
        cond = td[keys.LATENT_ACTION].clone().requires_grad_(True)
        actor.chain_log_prob(cond, td[keys.ACTION_CHAIN], steps=slice(-2, None)).sum().backward()
        assert cond.grad is not None and cond.grad.abs().sum() > 0
        assert actor.net.out.weight.grad.abs().sum() > 0


def test_dit_direct_density_eta0():
    """Recompute DDIM means by hand and evaluate Normal(mean, 0.1) on the stored chain."""
    actor = make(DiTActor, return_chain=True)
    td = actor(cond_td((3,)), seed=1)
    cond, chain = td[keys.LATENT_ACTION], td[keys.ACTION_CHAIN]
    ts = ddim_timesteps(100, K)
    assert ts == [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
    abar = actor.alphas_cumprod.double()
    expected = []
    with torch.no_grad():
        for k, t in enumerate(ts):
            x = chain[:, k]
            eps = actor.net(x, torch.tensor(float(t)), cond).double()
            ab = abar[t]
            ab_prev = abar[ts[k + 1]] if k + 1 < K else torch.tensor(1.0, dtype=torch.float64)
            x0 = (x.double() - (1 - ab).sqrt() * eps) / ab.sqrt()
            mean = ab_prev.sqrt() * x0 + (1 - ab_prev).sqrt() * eps  # eta = 0: sigma = 0
            expected.append(torch.distributions.Normal(mean, 0.1).log_prob(chain[:, k + 1].double()).sum(-1))
    expected = torch.stack(expected, 1).float()
    torch.testing.assert_close(td[keys.ACTION_CHAIN_LOG_PROB], expected, atol=2e-3, rtol=1e-4)
    # each step's residual is the injected floor noise: the chain is genuinely stochastic
    assert (chain[:, 1:] - chain[:, :-1]).abs().sum() > 0


def test_dit_eta1_sigma():
    actor = make(DiTActor, eta=1.0)
    grid = actor.sampling_grid(True, torch.device("cpu"), torch.float64)
    _, _, sigma = ddim_coefficients(actor._abar64, ddim_timesteps(100, K), 1.0)
    torch.testing.assert_close(grid["scale"], sigma.clamp_min(0.1))
    assert float(grid["scale"][-1]) == pytest.approx(0.1)  # last step: sigma 0, floored


@pytest.mark.parametrize("method", ["fixed", "sde"])
def test_flow_direct_density(method):
    actor = make(FlowMatchingActor, return_chain=True, noise_method=method)
    td = actor(cond_td((3,)), seed=2)
    cond, chain = td[keys.LATENT_ACTION], td[keys.ACTION_CHAIN]
    grid = flow_time_grid(K)
    sigma = flow_sde_sigma(grid, 0.5)
    expected = []
    with torch.no_grad():
        for k in range(K):
            t, t1 = float(grid[k]), float(grid[k + 1])
            dt = t - t1
            x = chain[:, k].double()
            v = actor.net(chain[:, k], torch.tensor(1000.0 * t), cond).double()
            if method == "fixed":
                mean, std = x - dt * v, 0.1
            else:
                s = float(sigma[k])
                mean = (x - t * v) * (1 - t1) + (x + (1 - t) * v) * (t1 - s**2 * dt / (2 * t))
                std = max(dt**0.5 * s, 0.1)
            expected.append(torch.distributions.Normal(mean, std).log_prob(chain[:, k + 1].double()).sum(-1))
    expected = torch.stack(expected, 1).float()
    torch.testing.assert_close(td[keys.ACTION_CHAIN_LOG_PROB], expected, atol=2e-3, rtol=1e-4)


@pytest.mark.parametrize("cls", ACTORS)
class TestBadInputs:
    def test_missing_key(self, cls):
        with pytest.raises(StemVLAInputError, match=r"missing input key \('latent', 'action'\)"):
            make(cls)(TensorDict({"x": torch.zeros(2, Q, D)}, [2]))

    def test_wrong_shape(self, cls):
        td = TensorDict({keys.LATENT_ACTION: torch.zeros(2, Q, D + 1)}, [2])
        with pytest.raises(
            StemVLAInputError,
            match=r"\('latent', 'action'\) expected shape \[\.\.\., 3, 16\], got \[2, 3, 17\]",
        ):
            make(cls)(td)

    def test_wrong_dtype(self, cls):
        td = TensorDict({keys.LATENT_ACTION: torch.zeros(2, Q, D, dtype=torch.long)}, [2])
        with pytest.raises(
            StemVLAInputError, match=r"\('latent', 'action'\) expected a floating-point dtype"
        ):
            make(cls)(td)

    def test_nan(self, cls):
        x = torch.zeros(2, Q, D)
        x[0, 0, 0] = float("nan")
        with pytest.raises(StemVLAInputError, match=r"\('latent', 'action'\) has 1 non-finite"):
            make(cls)(TensorDict({keys.LATENT_ACTION: x}, [2]))

    def test_bad_chain(self, cls):
        actor = make(cls, return_chain=True)
        cond = torch.randn(2, Q, D)
        with pytest.raises(
            StemVLAInputError, match=r"\('vla_action', 'chain'\) expected shape \[\.\.\., 11, 4, 7\]"
        ):
            actor.chain_log_prob(cond, torch.zeros(2, K, N, A))
        with pytest.raises(StemVLAInputError, match=r"\('vla_action', 'chain'\) has batch dims \[3\]"):
            actor.chain_log_prob(cond, torch.zeros(3, K + 1, N, A))
        with pytest.raises(StemVLAInputError, match=r"missing input key \('vla_action', 'chain'\)"):
            actor.log_prob(TensorDict({keys.LATENT_ACTION: cond}, [2]))

    def test_bad_config(self, cls):
        with pytest.raises(ValueError, match="min_std"):
            cls(cond_dim=D, chunk_len=N, min_std=0.0, **TINY)

    def test_set_runtime_is_all_or_nothing(self, cls):
        actor = cls(cond_dim=D, chunk_len=N, **TINY)
        actor.set_runtime(min_std=0.07, return_chain=True)
        assert actor.min_std == 0.07 and len(actor.out_keys) > 1
        steps = actor.num_inference_steps
        with pytest.raises(ValueError, match="min_std"):
            actor.set_runtime(num_inference_steps=1, min_std=-1.0)
        assert actor.min_std == 0.07 and actor.num_inference_steps == steps
        with pytest.raises(ValueError, match=r"set_runtime: unknown settings \['hidden_dim'\]"):
            actor.set_runtime(hidden_dim=4)
        with pytest.raises(ValueError, match="set_runtime: unknown settings"):
            actor.set_runtime(keys={"chunk": "c"})


def test_bad_schedule_options():
    with pytest.raises(ValueError, match="beta_schedule"):
        DiTActor(cond_dim=D, chunk_len=N, beta_schedule="nope", **TINY)
    with pytest.raises(ValueError, match="num_inference_steps"):
        DiTActor(cond_dim=D, chunk_len=N, num_inference_steps=101, **TINY)
    with pytest.raises(ValueError, match="noise_method"):
        FlowMatchingActor(cond_dim=D, chunk_len=N, noise_method="nope", **TINY)


if __name__ == "__main__":
    args, unknown = argparse.ArgumentParser().parse_known_args()
    pytest.main([__file__, "--capture", "no", "--exitfirst"] + unknown)
