"""A trained policy is an artifact: save_pretrained / from_pretrained round trips, self-contained loads."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file
from transformers import CLIPTextModel, ViTMAEModel

from stemvla import keys
from stemvla.modules.actors import FlowMatchingActor
from stemvla.modules.image_encoder import build_vit
from stemvla.modules.text_encoder import build_clip_text
from stemvla.modules.vggt import VGGTAggregator
from stemvla.normalize import FieldStats, Normalizer
from stemvla.policy import StemVLAPolicy, make_stemvla, model_config
from stemvla.synthetic import synthetic_batch

ROOT = Path(__file__).resolve().parents[2]


def _actions(policy: StemVLAPolicy, seed: int = 0) -> torch.Tensor:
    td = synthetic_batch(policy.config, batch_size=3)
    with torch.no_grad():
        return policy.eval()(td, seed=seed)[keys.ACTION_CHUNK]


@pytest.mark.parametrize("actor", ["dit", "flow"])
def test_round_trip_gives_identical_seeded_actions(actor, tmp_path):
    policy = make_stemvla("tiny", actor=actor)
    td = synthetic_batch(policy.config, batch_size=8)
    stats = FieldStats.compute(td[keys.ACTION_CHUNK].reshape(-1, 7) * 2 + 1)
    policy.set_normalizers(Normalizer(stats, mode="min_max"), Normalizer(FieldStats.compute(td[keys.STATE])))
    policy.save_pretrained(tmp_path)
    assert {p.name for p in tmp_path.iterdir()} == {"config.json", "model.safetensors", "README.md"}
    assert json.loads((tmp_path / "config.json").read_text()) == json.loads(
        json.dumps(policy.config.to_dict())
    )

    loaded = StemVLAPolicy.from_pretrained(tmp_path)
    assert type(loaded.actor) is type(policy.actor)
    assert loaded.action_normalizer.mode == "min_max" and loaded.state_normalizer.mode == "mean_std"
    for key, value in policy.state_dict().items():
        assert torch.equal(value, loaded.state_dict()[key]), key
    assert torch.equal(_actions(policy), _actions(loaded))


def test_pretrained_parts_load_from_the_artifact_alone(tmp_path, monkeypatch):
    """A config naming pretrained VGGT/MAE/CLIP loads without them: random-init stand-ins of the saved
    architectures, then the saved weights."""
    base = model_config("tiny")
    parts = tmp_path / "pretrained"
    build_clip_text(base.text).save_pretrained(parts / "clip")
    build_vit(base.image).save_pretrained(parts / "mae")
    aggregator = {k: v.contiguous() for k, v in VGGTAggregator(base.geometry.aggregator).state_dict().items()}
    (parts / "vggt").mkdir()
    save_file(aggregator, str(parts / "vggt" / "model.safetensors"))
    named = {
        "text.pretrained": str(parts / "clip"),
        "text.tokenizer": "byte",
        "image.pretrained": str(parts / "mae"),
        "geometry.pretrained": str(parts / "vggt"),
    }
    policy = make_stemvla(model_config("tiny", **named))
    assert not any(p.requires_grad for p in policy.encoder.module[1].net.clip.parameters())  # frozen
    policy.save_pretrained(tmp_path / "artifact")
    assert {"text_encoder", "image_encoder"} <= {p.name for p in (tmp_path / "artifact").iterdir()}

    shutil.rmtree(parts)  # the paths the config names no longer exist ...

    def refuse(*args, **kwargs):
        raise AssertionError("from_pretrained loaded pretrained weights")

    for cls in (CLIPTextModel, ViTMAEModel, VGGTAggregator):  # ... and nothing may try them
        monkeypatch.setattr(cls, "from_pretrained", refuse)
    loaded = StemVLAPolicy.from_pretrained(tmp_path / "artifact")
    assert loaded.config.geometry.pretrained == named["geometry.pretrained"]
    assert torch.equal(_actions(policy), _actions(loaded))


def test_hub_id_loads_from_the_hf_cache_offline(tmp_path):
    policy = make_stemvla("tiny", actor="flow")
    repo = tmp_path / "hub" / "models--stemvla--tiny-flow"
    commit = "0123456789abcdef0123456789abcdef01234567"
    policy.save_pretrained(repo / "snapshots" / commit)
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text(commit)
    code = f"""
        import torch
        from stemvla import keys
        from stemvla.policy import StemVLAPolicy
        from stemvla.synthetic import synthetic_batch
        policy = StemVLAPolicy.from_pretrained("stemvla/tiny-flow").eval()
        td = synthetic_batch(policy.config, batch_size=3)
        torch.save(policy(td, seed=0)[keys.ACTION_CHUNK], {str(tmp_path / "chunk.pt")!r})
    """
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_HUB_CACHE": str(tmp_path / "hub")}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    proc = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, env=env, timeout=600
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert torch.equal(torch.load(tmp_path / "chunk.pt"), _actions(policy))


def test_save_refuses_an_actor_the_config_cannot_rebuild(tmp_path):
    policy = make_stemvla("tiny")
    cfg = policy.config
    custom = policy.with_actor(FlowMatchingActor(cfg.hidden_size, cfg.chunk_size, num_cond_tokens=2))
    with pytest.raises(ValueError, match="actor.kind='dit'"):
        custom.save_pretrained(tmp_path)
