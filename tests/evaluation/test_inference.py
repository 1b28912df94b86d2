"""The policy as rollouts call it (stemvla.evaluation.inference): still history and actor settings,
both reported with the results."""

from __future__ import annotations

import pytest

from stemvla.configs.train import ConfigError, EvalConfig
from stemvla.evaluation import (
    EpisodeResult,
    InferencePolicy,
    actor_settings,
    markdown_table,
    still_history,
    summarize,
    with_actor_settings,
)


def test_still_history_hides_the_past_frames_from_the_policy_and_is_reported() -> None:
    import torch

    from stemvla import keys, make_stemvla
    from stemvla.synthetic import synthetic_batch
    from tests._actors import condition_sensitive

    policy = condition_sensitive(make_stemvla("tiny", actor="flow"))
    batch = synthetic_batch(policy.config, 2)
    moved = batch.clone()
    moved[keys.HISTORY_IMAGE][:, :-1] = torch.randint(
        0, 256, moved[keys.HISTORY_IMAGE][:, :-1].shape, dtype=torch.uint8
    )

    def chunk(module, td):
        torch.manual_seed(1)  # the same initial noise
        return module(td.clone())[keys.ACTION_CHUNK]

    plain = InferencePolicy(policy, amp=False)
    still = InferencePolicy(policy, amp=False, still_history=True)
    assert not torch.equal(chunk(plain, batch), chunk(plain, moved))  # the past frames matter ...
    assert torch.equal(chunk(still, batch), chunk(still, moved))  # ... and are not seen
    assert torch.equal(chunk(still, batch), chunk(plain, still_history(batch)))
    before = moved[keys.HISTORY_IMAGE].clone()
    still_history(moved)
    assert torch.equal(moved[keys.HISTORY_IMAGE], before)  # the caller's entries are left as they were
    cfg = EvalConfig(num_episodes=1, still_history=True)
    summary = summarize([EpisodeResult("libero_object", 0, 0, True, 10, 1.0)], cfg)
    assert summary["protocol"]["still_history"] is True
    assert "Still history" in markdown_table(summary)
    assert "still_history" not in summarize([], EvalConfig())["protocol"]


def test_actor_settings_are_changed_validated_and_reported() -> None:
    from stemvla import make_stemvla

    policy = make_stemvla("tiny", actor="flow")
    fewer = with_actor_settings(policy, {"num_inference_steps": "3"})
    assert fewer.actor.num_inference_steps == 3 and policy.actor.num_inference_steps == 10  # a copy
    assert actor_settings(fewer) == {
        "class": "FlowMatchingActor",
        "num_inference_steps": 3,
        "clip_sample": 1.5,
    }
    with pytest.raises(ConfigError, match=r"unknown settings \['steps'\]"):
        with_actor_settings(policy, {"steps": "3"})
    summary = summarize([], EvalConfig(), actor=actor_settings(fewer))
    assert "Actor: FlowMatchingActor (num_inference_steps=3, clip_sample=1.5)." in markdown_table(summary)
