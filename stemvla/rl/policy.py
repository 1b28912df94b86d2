"""The policy an RL run fine-tunes: built from an offline_bc run (or fresh), its sampler set up for RL,
and the executed chunk prefix of each decision.

Example:
    >>> from stemvla import make_stemvla
    >>> from stemvla.configs.rl import rl_config
    >>> executed_prefix(make_stemvla("tiny"), rl_config("quick", **{"algo.num_exec_steps": 2}))[1].num_steps
    2
"""

from __future__ import annotations

import warnings

from torch import nn

from stemvla import make_stemvla
from stemvla.configs.rl import RLConfig
from stemvla.modules.actors import DiTActor, FlowMatchingActor
from stemvla.policy import StemVLAConfig
from stemvla.rl.toy import toy_behaviour_cloning, toy_model_overrides
from stemvla.training import load_policy, read_checkpoint_config

__all__ = ["build_policy", "configure_actor", "executed_prefix", "policy_model_config"]


def configure_actor(actor: nn.Module, cfg: RLConfig) -> None:
    """Apply the RL sampler settings of ``cfg.model`` (std floor, noise clip, inference steps, DDIM
    eta for the DiT, the noise method for the flow actor) to an actor, in place, and validate them.

    Example:
        >>> from stemvla.configs.rl import rl_config
        >>> policy = make_stemvla("tiny")
        >>> configure_actor(policy.actor, rl_config("toy", **{"model.min_std": 0.05}))
        >>> policy.actor.min_std
        0.05
    """
    m = cfg.model
    settings: dict[str, object] = {"min_std": float(m.min_std), "noise_clip": m.noise_clip}
    if m.inference_steps is not None:
        settings["num_inference_steps"] = int(m.inference_steps)
    if isinstance(actor, DiTActor):
        settings["rl_eta"] = m.rl_eta
    elif isinstance(actor, FlowMatchingActor):
        settings["min_std"] = float(m.min_std if m.flow_min_std is None else m.flow_min_std)
        settings.update(
            noise_method=m.flow_noise_method,
            noise_std=float(m.flow_noise_std),
            noise_level=float(m.flow_noise_level),
        )
    actor.set_runtime(**settings)


def build_policy(cfg: RLConfig, *, pretrain: bool = True) -> nn.Module:
    """The policy to fine-tune: from ``model.init_from`` (an offline_bc run) or fresh (with a warning;
    on the toy env followed by ``model.toy_bc_steps`` of BC unless ``pretrain=False``).

    Example:
        >>> from stemvla.configs.rl import rl_config
        >>> import warnings
        >>> with warnings.catch_warnings():  # a fresh policy warns that init_from is not set
        ...     warnings.simplefilter("ignore")
        ...     build_policy(rl_config("quick"), pretrain=False).config.state_dim
        4
    """
    m = cfg.model
    if m.init_from:
        policy = load_policy(m.init_from)
        _warn_render_mode_mismatch(cfg)
    else:
        warnings.warn(
            f"online_finetune: model.init_from is not set, fine-tuning a fresh {m.preset!r} StemVLA "
            "(DPPO is meant to fine-tune a behaviour-cloned policy)",
            stacklevel=2,
        )
        overrides = dict(m.overrides)
        if cfg.env.kind == "toy":
            overrides = {**toy_model_overrides(cfg.env.toy_action_dim), **overrides}
        policy = make_stemvla(m.preset, actor=m.actor, **overrides)
        if cfg.env.kind == "toy" and m.toy_bc_steps and pretrain:
            toy_behaviour_cloning(policy, cfg, steps=m.toy_bc_steps)
    configure_actor(policy.actor, cfg)
    return policy


def _warn_render_mode_mismatch(cfg: RLConfig) -> None:
    """Warn when a LIBERO env renders in another mode than the offline_bc run evaluated in."""
    saved = read_checkpoint_config(cfg.model.init_from).get("train") or {}  # None: not an offline_bc run
    mode = (saved.get("eval") or {}).get("render_mode")
    if cfg.env.kind == "libero" and mode is not None and mode != cfg.env.render_mode:
        warnings.warn(
            f"online_finetune: {cfg.model.init_from} was evaluated on {mode!r} frames but env.render_mode="
            f"{cfg.env.render_mode!r}; the policy sees other images than it learned from "
            f"(set env.render_mode={mode} to match, docs/envs.md)",
            stacklevel=3,
        )


def executed_prefix(policy: nn.Module, cfg: RLConfig) -> nn.Module:
    """``policy`` followed by :class:`~stemvla.envs.chunking.ChunkPrefix` when ``algo.num_exec_steps`` is
    shorter than the chunk: each decision then runs that many actions in the env (the replanning
    interval the offline policy was evaluated with), and the loss averages over the same prefix."""
    from tensordict.nn import TensorDictSequential

    from stemvla.envs.chunking import ChunkPrefix

    m = cfg.algo.num_exec_steps
    if m is None or m >= policy.config.chunk_size:
        return policy
    return TensorDictSequential(policy, ChunkPrefix(m))


def policy_model_config(cfg: RLConfig) -> StemVLAConfig:
    """The model config the run will fine-tune (read from ``init_from``'s ``config.json`` if given).

    Example:
        >>> from stemvla.configs.rl import rl_config
        >>> policy_model_config(rl_config("quick")).state_dim
        4
    """
    from stemvla.policy import model_config, resolve_config

    if cfg.model.init_from:
        return StemVLAConfig.from_dict(read_checkpoint_config(cfg.model.init_from)["model"])
    overrides = dict(cfg.model.overrides)
    if cfg.env.kind == "toy":
        overrides = {**toy_model_overrides(cfg.env.toy_action_dim), **overrides}
    return resolve_config(model_config(cfg.model.preset, actor=cfg.model.actor, **overrides))
