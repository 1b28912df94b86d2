"""DPPO-style PPO over the denoising chain: invariants of ChainActor, DenoisingPPOLoss and advantages."""

from __future__ import annotations

import argparse

import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives.llm import MCAdvantage
from torchrl.objectives.value import GAE

from stemvla import keys, make_stemvla
from stemvla.modules.actors import ChainActor, DiTActor, FlowMatchingActor
from stemvla.modules.critic import ValueHead
from stemvla.objectives.rl import EXEC_MASK, DenoisingPPOLoss, add_values, group_advantage

ACTORS = ["dit", "flow", "flow_sde"]


def _actor(kind: str, **kw) -> DiTActor | FlowMatchingActor:
    common = dict(cond_dim=8, chunk_len=4, action_dim=3, num_cond_tokens=2, hidden_dim=16, depth=1)
    if kind == "dit":
        return DiTActor(**common, rl_eta=1.0, clip_sample=1.5, **kw)
    if kind == "flow_sde":
        return FlowMatchingActor(**common, noise_method="sde", **kw)
    return FlowMatchingActor(**common, **kw)


class _Holder(torch.nn.Module):
    """The loss only needs ``policy.actor`` when the latents are given."""

    def __init__(self, actor):
        super().__init__()
        self.actor = actor


def _batch(actor, chain_actor, b=6, seed=0):
    torch.manual_seed(seed)
    td = TensorDict({keys.LATENT_ACTION: torch.randn(b, actor.num_cond_tokens, actor.cond_dim)}, [b])
    chain_actor(td, seed=seed)
    td["advantage"] = torch.randn(b, 1)
    td["value_target"] = torch.rand(b, 1)
    return td


class TestChainActor:
    @pytest.mark.parametrize("kind", ACTORS)
    def test_matches_actor_rl_sampling_without_frozen_steps(self, kind):
        actor = _actor(kind)
        cond = torch.randn(5, 2, 8)
        ref = actor.get_new_version(return_chain=True).sample(cond, seed=3)
        out = ChainActor(actor).sample(cond, seed=3)
        for k in ("chunk", "chain", "chain_log_prob", "noise"):
            torch.testing.assert_close(out[k], ref[k], rtol=0, atol=0)

    @pytest.mark.parametrize("kind", ["dit", "flow"])
    def test_frozen_prefix_and_greedy(self, kind):
        actor = _actor(kind)
        ca = ChainActor(actor, ft_steps=4)
        assert ca.first_ft_step == actor.num_inference_steps - 4
        assert all(not p.requires_grad for p in ca.frozen.parameters())
        assert ca.actor is actor
        g = ca.greedy()
        td = TensorDict({keys.LATENT_ACTION: torch.randn(3, 2, 8)}, [3])
        a = g(td.clone(), seed=1)[keys.ACTION_CHUNK]
        assert torch.equal(a, g(td.clone(), seed=1)[keys.ACTION_CHUNK])
        assert keys.ACTION_CHAIN not in g(td.clone()).keys(True)
        # without frozen steps, greedy = the actor's own inference sampler (DDIM eta=0 / Euler ODE)
        ref = actor.sample(td[keys.LATENT_ACTION], seed=1)["chunk"]
        torch.testing.assert_close(ChainActor(actor).greedy()(td.clone(), seed=1)[keys.ACTION_CHUNK], ref)

    @pytest.mark.parametrize("kind", ["dit", "flow"])
    def test_explore_frozen_false_explores_only_the_fine_tuned_steps(self, kind):
        actor = _actor(kind) if kind == "flow" else _actor(kind).get_new_version(rl_eta=0.0)
        cond = torch.randn(5, 2, 8)
        ca = ChainActor(actor, ft_steps=2, explore_frozen=False, x0_clip=1.5)
        out = ca.sample(cond, seed=0)
        k0 = ca.first_ft_step
        dist, x_next = actor.chain_dist_and_target(cond, out["chain"], steps=slice(None, k0), x0_clip=1.5)
        torch.testing.assert_close(x_next, dist.loc)  # frozen steps: exactly their means
        dist_ft, x_ft = actor.chain_dist_and_target(cond, out["chain"], steps=slice(k0, None), x0_clip=1.5)
        assert (x_ft - dist_ft.loc).abs().mean() > 0.01  # they explore (the last step is clamped)
        # the frozen part is the greedy sampler's path: same x_K, same means up to the first
        # fine-tuned step, so greedy's output is that chain's deterministic continuation
        greedy = ca.sample(cond, seed=0, deterministic=True)["chunk"]
        x = out["chain"][:, k0]
        grid = actor.sampling_grid(True, x.device, x.dtype)
        for k in range(k0, actor.num_inference_steps):
            kk = torch.full((5,), k, dtype=torch.long)
            x = actor.transition(x, kk, cond, grid, x0_clip=1.5)[0]
        if actor.clip_sample is not None:
            x = x.clamp(-actor.clip_sample, actor.clip_sample)
        torch.testing.assert_close(x, greedy)
        # the default (DPPO) explores in every step
        explored = ChainActor(actor, ft_steps=2, x0_clip=1.5).sample(cond, seed=0)["chain"]
        d_all, x_all = actor.chain_dist_and_target(cond, explored, steps=slice(None, k0), x0_clip=1.5)
        assert (x_all - d_all.loc).abs().mean() > 0.01

    def test_bad_ft_steps(self):
        with pytest.raises(ValueError, match="ft_steps"):
            ChainActor(_actor("dit"), ft_steps=0)
        with pytest.raises(TypeError):
            ChainActor(torch.nn.Linear(2, 2))


class TestDenoisingPPOLoss:
    @pytest.mark.parametrize("kind", ACTORS)
    @pytest.mark.parametrize("ft", [10, 3])
    def test_first_update_ratio_is_exactly_one(self, kind, ft):
        actor = _actor(kind)
        ca = ChainActor(actor, ft_steps=ft)
        td = _batch(actor, ca)
        loss = DenoisingPPOLoss(_Holder(actor), ft_steps=ft, clip_epsilon=0.01)
        out = loss(td)
        assert float(out["ratio_dev"]) == 0.0
        assert float(out["clip_fraction"]) == 0.0 and float(out["approx_kl"]) == 0.0

    @pytest.mark.parametrize("kind", ACTORS)
    def test_log_prob_matches_direct_normal_density(self, kind):
        actor = _actor(kind)
        ca = ChainActor(actor, ft_steps=5)
        td = _batch(actor, ca)
        chain = td[keys.ACTION_CHAIN]
        stored = td[keys.ACTION_CHAIN_LOG_PROB]
        assert torch.isfinite(stored).all()
        # direct: torch.distributions.Normal over the last 5 transitions, mean over (n, A)
        dist = actor.chain_dist(td[keys.LATENT_ACTION], chain, steps=slice(5, None))
        direct = dist.log_prob(chain[:, 6:]).mean(dim=(-1, -2))
        loss = DenoisingPPOLoss(_Holder(actor), ft_steps=5)
        new, _ = loss.log_prob(td)
        torch.testing.assert_close(new, direct, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(loss.old_log_prob(td), direct, rtol=1e-5, atol=1e-5)
        # the std floor holds on every fine-tuned step
        assert float(dist.scale.min()) >= actor.min_std - 1e-7

    def test_flow_x0_clip_is_consistent_and_bounds_the_means(self):
        actor = _actor("flow")
        ca = ChainActor(actor, ft_steps=6, x0_clip=0.5)
        td = _batch(actor, ca)
        loss = DenoisingPPOLoss(_Holder(actor), ft_steps=6, x0_clip=0.5)
        assert float(loss(td)["ratio_dev"]) == 0.0
        cond, chain = td[keys.LATENT_ACTION], td[keys.ACTION_CHAIN]
        dist, _ = actor.chain_dist_and_target(cond, chain, x0_clip=0.5)
        # loc = x - dt (x - x0) / t with |x0| <= 0.5: the implied action of every step is bounded
        grid = actor.sampling_grid(True, chain.device, chain.dtype)
        t, dt = grid["t"][:, None, None], grid["dt"][:, None, None]
        x0 = chain[:, :-1] - t * (chain[:, :-1] - dist.loc) / dt
        assert float(x0.abs().max()) <= 0.5 + 1e-4
        # without the clip the loss equals the actor's own density
        plain, _ = actor.chain_dist_and_target(cond, chain)
        torch.testing.assert_close(plain.loc, actor.chain_dist(cond, chain).loc)

    def test_executed_prefix_and_mask(self):
        actor = _actor("dit")
        td = _batch(actor, ChainActor(actor))
        lp = actor.chain_log_prob(td[keys.LATENT_ACTION], td[keys.ACTION_CHAIN])  # [B, K, n]
        loss = DenoisingPPOLoss(_Holder(actor), num_exec_steps=2)
        torch.testing.assert_close(loss.old_log_prob(td), lp[..., :2].sum(-1) / (2 * 3))
        summed = DenoisingPPOLoss(_Holder(actor), num_exec_steps=2, log_prob_reduction="sum")
        torch.testing.assert_close(summed.old_log_prob(td), lp[..., :2].sum(-1))
        mask = torch.ones(6, 4, dtype=torch.bool)
        mask[0, 1:] = False  # episode 0 ended after the first action
        td[EXEC_MASK] = mask
        got = loss.old_log_prob(td)
        torch.testing.assert_close(got[0], lp[0, :, 0] / 3)
        torch.testing.assert_close(got[1:], lp[1:, :, :2].sum(-1) / 6)

    def test_frozen_copy_unchanged_and_gradients_reach_only_the_actor(self):
        policy = make_stemvla("tiny", use_history=False, use_fsgwp=False, use_pixel_head=False)
        from stemvla.synthetic import synthetic_batch

        ca = ChainActor(policy.actor, ft_steps=3)
        rollout = policy.with_actor(ca)
        critic = ValueHead.for_policy(policy, hidden_dim=16)
        td = rollout(synthetic_batch(policy.config, batch_size=8), seed=0)
        td["advantage"] = torch.randn(8, 1)
        td["value_target"] = torch.rand(8, 1)
        loss = DenoisingPPOLoss(policy, critic, ft_steps=3, clip_epsilon=0.2)
        frozen_before = {k: v.clone() for k, v in ca.frozen.state_dict().items()}
        actor_before = {k: v.clone() for k, v in policy.actor.state_dict().items()}

        out = loss(td)
        out["loss_objective"].backward()
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.actor.parameters())
        assert all(p.grad is None for p in policy.encoder.parameters())
        assert all(p.grad is None for p in critic.parameters())
        assert all(p.grad is None for p in ca.frozen.parameters())
        policy.zero_grad(set_to_none=True)
        loss(td)["loss_critic"].backward()
        assert all(p.grad is None for p in policy.parameters())
        assert any(p.grad is not None for p in critic.parameters())

        ids = {id(p) for p in loss.actor_parameters()}
        assert ids == {id(p) for p in policy.actor.parameters()}
        opt = torch.optim.Adam(loss.actor_parameters(), lr=1e-2)
        for _ in range(3):
            opt.zero_grad()
            loss(td)["loss_objective"].backward()
            opt.step()
        assert all(torch.equal(v, frozen_before[k]) for k, v in ca.frozen.state_dict().items())
        assert any(not torch.equal(v, actor_before[k]) for k, v in policy.actor.state_dict().items())
        # after the update the ratio moved, and the clip bounds the objective's gradient
        assert float(loss(td)["ratio_dev"]) > 0

    @pytest.mark.parametrize("kind", ["dit", "flow"])
    def test_positive_advantage_raises_likelihood(self, kind):
        """The PPO direction: a step on a positive advantage makes the sampled chain more likely."""
        actor = _actor(kind)
        ca = ChainActor(actor, ft_steps=4)
        td = _batch(actor, ca, b=16)
        td["advantage"] = torch.linspace(-1, 1, 16)[:, None]
        loss = DenoisingPPOLoss(_Holder(actor), ft_steps=4, clip_epsilon=0.5)
        opt = torch.optim.SGD(actor.parameters(), lr=0.05)
        before, _ = loss.log_prob(td)
        opt.zero_grad()
        loss(td)["loss_objective"].backward()
        opt.step()
        after, _ = loss.log_prob(td)
        delta = (after - before).detach().mean(-1)
        assert float(delta[-4:].mean()) > float(delta[:4].mean())

    @pytest.mark.parametrize("kind", ["dit", "flow"])
    def test_kl_anchor_is_zero_at_the_start_and_pulls_back(self, kind):
        """loss_kl_ref: 0 for the policy it was built from; after a step away it is > 0 and its
        gradient moves the actor back; the frozen reference is not among the trained parameters."""
        actor = _actor(kind)
        ca = ChainActor(actor, ft_steps=4)
        td = _batch(actor, ca, b=16)
        loss = DenoisingPPOLoss(_Holder(actor), ft_steps=4, clip_epsilon=0.5, kl_coeff=2.0)
        out = loss(td)
        assert "loss_kl_ref" in loss.out_keys and float(out["loss_kl_ref"]) == 0.0
        trained = {id(p) for p in loss.actor_parameters()}
        assert not trained & {id(p) for p in loss.reference_actor.parameters()}
        with torch.no_grad():
            for p in actor.parameters():
                p.add_(0.05 * torch.randn_like(p))
        out = loss(td)
        kl = float(out["kl_ref"])
        assert kl > 0 and float(out["loss_kl_ref"]) == pytest.approx(2.0 * kl)
        opt = torch.optim.SGD(actor.parameters(), lr=0.05)
        opt.zero_grad()
        out["loss_kl_ref"].backward()
        opt.step()
        assert float(loss(td)["kl_ref"]) < kl
        assert "loss_kl_ref" not in DenoisingPPOLoss(_Holder(actor), ft_steps=4).out_keys
        with pytest.raises(ValueError, match="kl_coeff must be >= 0, got -1.0"):
            DenoisingPPOLoss(_Holder(actor), kl_coeff=-1.0)

    def test_clip_schedule_ratio_level_and_keys(self):
        actor = _actor("dit")
        loss = DenoisingPPOLoss(_Holder(actor), ft_steps=5, clip_epsilon=0.01, clip_epsilon_base=0.001)
        c = loss.clip_coefs
        assert c[0] == pytest.approx(0.001) and c[-1] == pytest.approx(0.01) and (c.diff() > 0).all()
        td = _batch(actor, ChainActor(actor))
        chain_loss = DenoisingPPOLoss(_Holder(actor), ratio_level="chain")
        assert float(chain_loss(td)["ratio_dev"]) == 0.0
        td = td.rename_key_("advantage", "adv")
        loss.set_keys(advantage="adv")
        assert "adv" in loss.in_keys and torch.isfinite(loss(td)["loss_objective"])
        with pytest.raises(ValueError):
            loss.set_keys(nonsense="x")
        with pytest.raises(ValueError, match="ratio_level"):
            DenoisingPPOLoss(_Holder(actor), ratio_level="token")
        with pytest.raises(ValueError, match="ft_steps"):
            DenoisingPPOLoss(_Holder(actor), ft_steps=11)

    def test_bad_inputs_name_the_key(self):
        actor = _actor("dit")
        td = _batch(actor, ChainActor(actor))
        loss = DenoisingPPOLoss(_Holder(actor))
        bad = td.clone()
        bad[keys.ACTION_CHAIN_LOG_PROB] = bad[keys.ACTION_CHAIN_LOG_PROB][:, :5]
        with pytest.raises(ValueError, match="chain_log_prob"):
            loss(bad)
        bad = td.clone()
        del bad["advantage"]
        with pytest.raises(ValueError, match="advantage"):
            loss(bad)


class TestAdvantages:
    def test_gae_over_decisions_from_add_values(self):
        policy = make_stemvla("tiny", use_history=False, use_fsgwp=False, use_pixel_head=False)
        from stemvla.synthetic import synthetic_batch

        obs = synthetic_batch(policy.config, batch_size=6).exclude(keys.ACTION_CHUNK, keys.ACTION_IS_PAD)
        td = obs.reshape(2, 3)
        done = torch.tensor([[False, False, True], [False, False, False]]).unsqueeze(-1)
        td["next"] = obs.reshape(2, 3).clone()
        td["next", "reward"] = done.float()
        td["next", "done"] = done
        td["next", "terminated"] = done
        critic = ValueHead.for_policy(policy, hidden_dim=8, out_bias_init=0.5)
        add_values(td, policy, critic)
        assert td[keys.LATENT_ACTION].shape == (2, 3, 2, 32)
        assert torch.allclose(td["state_value"], torch.full((2, 3, 1), 0.5))
        GAE(gamma=0.9, lmbda=1.0, value_network=None)(td)
        # terminal success: advantage of the last step = r - V = 0.5; no bootstrap through the done
        assert td["advantage"][0, 2].item() == pytest.approx(0.5)
        assert td["advantage"][1, 2].item() == pytest.approx(0.9 * 0.5 - 0.5)

    def test_group_advantage_uses_mc_advantage(self):
        gid = torch.tensor([[1, 1, 1, 1, 1, 1], [2, 2, 2, 2, 2, 2]])[..., None]
        rew = torch.tensor([[0.0, 1.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0, 0.0, 0.0]])[..., None]
        done = torch.tensor(
            [[False, True, False, True, False, False], [False, False, True, False, True, False]]
        )
        batch = TensorDict({"group_id": gid, "next": {"reward": rew, "done": done[..., None]}}, [2, 6])
        mc = MCAdvantage(grpo_size=2, prompt_key="group_id", trajectory_return="sum")
        out = group_advantage(batch, mc)
        # group 1: returns (1, 0) -> +-0.7071; group 2: returns (1, 0) too; unfinished tails dropped
        assert out.shape[0] == 4 + 5
        adv = out["advantage"].squeeze(-1)
        assert torch.allclose(adv.abs(), torch.full_like(adv, 0.7071), atol=1e-4)

    def test_group_advantage_joins_episodes_cut_by_the_batch_end(self):
        """Two batches of one env row, group size 2: episode A ends in batch 1, episode B runs from
        the end of batch 1 into batch 2. With ``tails`` B completes the group (its 3 steps in order);
        without, B's head is lost and its rest dropped (it began before batch 2)."""

        def batch(steps, rew, done):
            return TensorDict(
                {
                    "group_id": torch.full((1, len(steps), 1), 7),
                    "decision_count": torch.tensor(steps)[None, :, None],
                    "next": {
                        "reward": torch.tensor(rew)[None, :, None],
                        "done": torch.tensor(done)[None, :, None],
                    },
                },
                [1, len(steps)],
            )

        first = batch([0, 1, 0], [0.0, 1.0, 0.0], [False, True, False])
        second = batch([1, 2, 0], [0.0, 0.0, 0.0], [False, True, False])
        for tails, expect in (({}, 2 + 3), (None, None)):
            mc = MCAdvantage(grpo_size=2, prompt_key="group_id", trajectory_return="sum")
            assert group_advantage(first, mc, step_key="decision_count", tails=tails) is None
            out = group_advantage(second, mc, step_key="decision_count", tails=tails)
            if expect is None:
                assert out is None
                continue
            assert out.shape[0] == expect
            assert out["decision_count"].flatten().tolist() == [0, 1, 0, 1, 2]
            adv = out["advantage"].flatten()
            assert adv[:2].gt(0).all() and adv[2:].lt(0).all()  # A succeeded, B failed
            assert tails[0]["decision_count"].flatten().tolist() == [0]  # the next episode's first step waits
        # a row that does not continue the waiting tail (its env restarted) leaves the tail out
        mc = MCAdvantage(grpo_size=2, prompt_key="group_id", trajectory_return="sum")
        tails = {}
        group_advantage(first, mc, step_key="decision_count", tails=tails)
        restarted = batch([0, 1, 0], [0.0, 0.0, 0.0], [False, True, False])
        out = group_advantage(restarted, mc, step_key="decision_count", tails=tails)
        assert out["decision_count"].flatten().tolist() == [0, 1, 0, 1]  # A, then the fresh episode

    def test_group_advantage_mixed_only_drops_uniform_groups(self):
        gid = torch.tensor([[1, 1, 1, 1]])[..., None]
        rew = torch.zeros(1, 4, 1)
        done = torch.tensor([[False, True, False, True]])[..., None]
        batch = TensorDict({"group_id": gid, "next": {"reward": rew, "done": done}}, [1, 4])
        mc = MCAdvantage(
            grpo_size=2, prompt_key="group_id", trajectory_return="sum", keep_return_bounds=(0.0, 1.0)
        )
        assert group_advantage(batch, mc) is None
        assert mc.get_stats()["dropped_groups"] == 1


def _bandit_greedy_success(ca, cond, target) -> float:
    chunk = ca.sample(cond, deterministic=True, seed=123)["chunk"]
    return float(((chunk - target).abs().amax(-1) < 0.25)[:, :2].all(-1).float().mean())


@pytest.mark.parametrize("kind", ["dit", "flow"])
def test_sparse_reward_bandit_learns_with_each_actor(kind):
    """Sampler + DenoisingPPOLoss alone, without env or backbone: BC each actor to a target shifted
    by +0.3 (greedy success 0), then PPO on a sparse success reward (the first two executed actions
    within 0.25 of the target) must bring greedy success up. Both actors learn here, so the flow
    actor's flat ToyVLAEnv result (docs/results/rl.md) is not a broken flow log-prob or sampler."""
    from stemvla.objectives import DiffusionActionLoss, FlowMatchingActionLoss

    torch.manual_seed(0)
    common = dict(cond_dim=16, chunk_len=4, action_dim=2, hidden_dim=32, depth=2, clip_sample=1.5)
    if kind == "dit":
        actor, bc_cls, x0_clip = DiTActor(**common, rl_eta=0.0, min_std=0.1), DiffusionActionLoss, None
    else:
        actor, bc_cls, x0_clip = (
            FlowMatchingActor(**common, noise_std=0.05, min_std=0.05),
            FlowMatchingActionLoss,
            1.5,
        )
    cond = torch.randn(64, 1, 16)
    target = (0.8 * torch.tanh(cond[:, 0, :2]))[:, None].expand(64, 4, 2)
    bc = bc_cls(actor)
    opt = torch.optim.Adam(actor.parameters(), lr=2e-3)
    for _ in range(200):
        out = bc(TensorDict({keys.LATENT_ACTION: cond, keys.ACTION_CHUNK: target + 0.3}, [64]))
        loss = sum(v for k, v in out.items() if k.startswith("loss_"))
        opt.zero_grad()
        loss.backward()
        opt.step()
    ca = ChainActor(actor, x0_clip=x0_clip)
    ppo = DenoisingPPOLoss(_Holder(actor), clip_epsilon=0.05, x0_clip=x0_clip)
    before = _bandit_greedy_success(ca, cond, target)
    opt = torch.optim.Adam(actor.parameters(), lr=3e-4)
    for it in range(10):
        td = TensorDict({keys.LATENT_ACTION: cond.repeat(8, 1, 1)}, [512])
        ca(td, seed=it)
        hit = (td[keys.ACTION_CHUNK] - target.repeat(8, 1, 1)).abs().amax(-1) < 0.25
        td["advantage"] = hit[:, :2].all(-1).float()[:, None]
        for _ in range(4):
            for mb in torch.randperm(512).split(128):
                loss = ppo(td[mb])["loss_objective"]
                opt.zero_grad()
                loss.backward()
                opt.step()
    after = _bandit_greedy_success(ca, cond, target)
    assert before <= 0.2 and after >= before + 0.5, (before, after)


if __name__ == "__main__":
    args, unknown = argparse.ArgumentParser().parse_known_args()
    pytest.main([__file__, "--capture", "no", "--exitfirst"] + unknown)
