"""stemvla.rl.policy: the sampler settings an RL run applies, and the render-mode warning of a policy
loaded from an offline_bc run."""

from __future__ import annotations

import warnings

from stemvla import make_stemvla, training
from stemvla.configs.rl import rl_config
from stemvla.rl.policy import build_policy, configure_actor


def test_configure_actor_applies_the_sampler_settings():
    over = {
        "model.min_std": 0.07,
        "model.noise_clip": 2.0,
        "model.inference_steps": 4,
        "model.rl_eta": 0.5,
    }
    dit = make_stemvla("tiny").actor
    configure_actor(dit, rl_config("toy", **over))
    assert (dit.min_std, dit.noise_clip, dit.num_inference_steps, dit.rl_eta) == (0.07, 2.0, 4, 0.5)
    flow = make_stemvla("tiny", actor="flow").actor
    configure_actor(
        flow, rl_config("toy", **over, **{"model.flow_noise_method": "sde", "model.flow_min_std": 0.02})
    )
    assert (flow.min_std, flow.noise_method, flow.num_inference_steps) == (0.02, "sde", 4)


def test_warns_when_the_env_renders_other_frames_than_the_policy_learned_from(tmp_path):
    from stemvla.configs.train import train_config

    bc = train_config("default")
    bc.eval.render_mode = "fast"  # a run made before the default became lowpoly
    ckpt = training.save_checkpoint(tmp_path / "ckpt", make_stemvla("tiny"), train_config=bc)
    hits = {}
    for mode in ("lowpoly", "fast"):
        cfg = rl_config("libero", **{"model.init_from": str(ckpt), "env.render_mode": mode})
        with warnings.catch_warnings(record=True) as rec:
            warnings.simplefilter("always")
            build_policy(cfg)
        hits[mode] = [str(w.message) for w in rec if "render_mode" in str(w.message)]
    assert hits["fast"] == []
    assert len(hits["lowpoly"]) == 1
    assert "evaluated on 'fast' frames but env.render_mode='lowpoly'" in hits["lowpoly"][0]
