"""make_stemvla and build_stemvla read the caller's config and never modify it."""

from __future__ import annotations

import copy

from stemvla.modules.actors import DiTActor, FlowMatchingActor
from stemvla.policy import build_stemvla, make_stemvla, model_config


def test_make_stemvla_keeps_and_does_not_mutate_the_callers_config():
    cfg = model_config("tiny", actor="flow")
    before = copy.deepcopy(cfg.to_dict())
    policy = make_stemvla(cfg)
    assert isinstance(policy.actor, FlowMatchingActor)  # the config's actor, not a default DiT
    assert cfg.to_dict() == before
    assert policy.config is not cfg

    other = make_stemvla(cfg, actor="dit", hidden_size=48, **{"backbone.num_layers": 1})
    assert isinstance(other.actor, DiTActor) and other.config.backbone.num_layers == 1
    assert cfg.to_dict() == before

    build_stemvla(cfg)
    assert cfg.to_dict() == before


def test_model_config_copies_a_config_deeply():
    cfg = model_config("tiny")
    derived = model_config(cfg, actor="flow", **{"actor.depth": 3})
    assert (cfg.actor.kind, cfg.actor.depth) == ("dit", 1)
    assert (derived.actor.kind, derived.actor.depth) == ("flow", 3)
