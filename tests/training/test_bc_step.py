"""The BC policy builder, its objective, the train step and the validation losses."""

from __future__ import annotations

import pytest
import torch

from stemvla.configs.train import ConfigError, TrainConfig, train_config
from stemvla.data.replay_buffer import make_replay_buffer
from stemvla.training.bc_data import synthetic_source
from stemvla.training.bc_step import TrainStep, build_policy, evaluate_batches, make_loss_module


def test_loss_module_follows_optim() -> None:
    flow = train_config("quick", actor="flow", **{"optim.flow_time": "beta", "optim.noise_draws": "4"})
    loss = make_loss_module(build_policy(flow), flow)
    assert (loss.action_loss.time_sampling, loss.action_loss.repeated_diffusion_steps) == ("beta", 4)
    assert loss.action_coeff == flow.optim.action_coeff
    # FSGWP weight: the actor's own unless set (docs/presets.md)
    assert flow.optim.geometry_coeff is None and loss.geometry_coeff.item() == pytest.approx(0.1)
    set_flow = train_config("quick", actor="flow", **{"optim.geometry_coeff": "0.3"})
    assert make_loss_module(build_policy(set_flow), set_flow).geometry_coeff.item() == (pytest.approx(0.3))
    bare = TrainConfig(model="tiny")  # built without train_config
    assert make_loss_module(build_policy(bare), bare).geometry_coeff.item() == (pytest.approx(0.1))
    # the flow actor samples with 2 Euler steps unless model.actor.num_inference_steps says otherwise
    assert build_policy(flow).actor.num_inference_steps == 2
    assert build_policy(train_config("quick")).actor.num_inference_steps == 10
    five = train_config("quick", actor="flow", **{"model.actor.num_inference_steps": "5"})
    assert build_policy(five).actor.num_inference_steps == 5
    default = train_config("quick", actor="flow")
    assert make_loss_module(build_policy(default), default).action_loss.time_sampling == "uniform"
    dit = train_config("quick", **{"optim.flow_time": "beta"})
    with pytest.raises(ConfigError, match="optim.flow_time='beta' applies to the flow actor only.*DiTActor"):
        make_loss_module(build_policy(dit), dit)
    bad = train_config("quick", actor="flow")
    bad.optim.flow_time = "logit"  # the command line refuses it (a Literal field); code can still set it
    with pytest.raises(ConfigError, match="optim .*time_sampling must be one of.*got 'logit'"):
        make_loss_module(build_policy(bad), bad)
    zero = train_config("quick", **{"optim.noise_draws": "0"})
    with pytest.raises(ConfigError, match="repeated_diffusion_steps must be >= 1, got 0"):
        make_loss_module(build_policy(zero), zero)


def test_build_policy_is_seeded_and_refuses_a_bad_model_key_in_one_line() -> None:
    cfg = train_config("quick")
    a, b = build_policy(cfg), build_policy(cfg)
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    with pytest.raises(ConfigError, match="nope") as exc:
        build_policy(train_config("quick", **{"model.backbone.nope": "1"}))
    assert "\n" not in str(exc.value)


def test_validation_losses_repeat_and_leave_the_global_rng_alone(tmp_path) -> None:
    cfg = train_config("quick", **{"model.camera_size": "32"})
    policy = build_policy(cfg)
    step_fn = TrainStep(make_loss_module(policy, cfg))
    sizes = dict(batch_size=2, history=policy.config.history_len, chunk=policy.config.chunk_size)
    source = synthetic_source(cfg, 32, num_episodes=2, length=6)

    def losses() -> dict[str, float]:
        buffer = make_replay_buffer(source, scratch_dir=tmp_path, seed=0, replacement=False, **sizes)
        return evaluate_batches(step_fn, buffer, 2, torch.device("cpu"), amp=False)

    torch.manual_seed(0)
    first = losses()
    after = torch.rand(1)
    torch.manual_seed(0)
    assert losses() == first and torch.equal(torch.rand(1), after)
    assert {"loss", "loss_action"} <= set(first) and step_fn.training
