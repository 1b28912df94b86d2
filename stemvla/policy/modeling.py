"""The assembled StemVLA policy, :class:`StemVLAPolicy`, and :func:`build_stemvla` (config -> policy).

:class:`StemVLAPolicy` is a thin class over two :class:`~tensordict.nn.TensorDictSequential` chains:

* ``encoder``: history encoder (optional), text, state and image encoders, then the GPT-2 backbone;
* ``heads``: FSGWP and the pixel head (training only, each optional);

plus the ``actor`` (DiT or flow matching, or any module that reads ``("latent","action")`` and
writes ``("vla_action","chunk")``). ``policy(td)`` is the inference path (no heads) and writes the
un-normalized chunk; :meth:`StemVLAPolicy.forward_train` is the training path used by
:class:`~stemvla.objectives.StemVLALoss`.

Example:
    >>> import torch
    >>> from stemvla.policy import make_stemvla
    >>> from stemvla.synthetic import synthetic_batch
    >>> policy = make_stemvla("tiny", actor="flow")
    >>> td = synthetic_batch(policy.config, batch_size=2)
    >>> policy(td)["vla_action", "chunk"].shape
    torch.Size([2, 4, 7])
"""

from __future__ import annotations

import copy
import dataclasses
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torch import nn

from stemvla import keys
from stemvla._checks import check_tensor
from stemvla.modules.actors import DiTActor, FlowMatchingActor
from stemvla.modules.backbone import StemBackbone
from stemvla.modules.heads import FutureGeometryHead, FutureImageHead
from stemvla.modules.history_encoder import HistoryEncoder
from stemvla.modules.image_encoder import ImageEncoder
from stemvla.modules.state_encoder import StateEncoder
from stemvla.modules.text_encoder import TextEncoder
from stemvla.modules.vggt import VGGTAggregator, VGGTFeatureEncoder
from stemvla.normalize import Normalizer, identity_normalizer
from stemvla.policy.config import StemVLAConfig, resolve_config

NestedKey = str | tuple[str, ...]


class StemVLAPolicy(TensorDictModuleBase):
    """StemVLA: encoders + GPT-2 backbone + foresight heads (training) + action head.

    Args:
        encoder: TensorDictSequential ending in the backbone (writes the two latents).
        actor: reads ``("latent","action")``, writes ``("vla_action","chunk")`` (normalized units).
        geometry_head, image_head: optional training heads.
        geometry_encoder: frozen per-frame feature encoder that labels FSGWP targets when the batch has
            no cached ``("target","future_geometry")``.
        action_normalizer, state_normalizer: :class:`~stemvla.normalize.Normalizer` (identity if None).
        config: the :class:`StemVLAConfig` it was built from (saved with checkpoints).
    """

    def __init__(
        self,
        encoder: TensorDictSequential,
        actor: TensorDictModuleBase,
        *,
        geometry_head: TensorDictModuleBase | None = None,
        image_head: TensorDictModuleBase | None = None,
        geometry_encoder: nn.Module | None = None,
        action_normalizer: Normalizer | None = None,
        state_normalizer: Normalizer | None = None,
        config: StemVLAConfig | None = None,
    ) -> None:
        super().__init__()
        self.encoder = encoder
        self.actor = actor
        self.geometry_head = geometry_head
        self.image_head = image_head
        self.geometry_encoder = geometry_encoder
        self.action_normalizer = (
            action_normalizer if action_normalizer is not None else identity_normalizer(7)
        )
        self.state_normalizer = state_normalizer if state_normalizer is not None else identity_normalizer(8)
        self.config = config
        self.in_keys = list(dict.fromkeys(k for k in encoder.in_keys if k not in encoder.out_keys))
        self.out_keys = [keys.ACTION_CHUNK]

    # ------------------------------------------------------------------ paths
    def _prepare(self, td: TensorDictBase) -> TensorDictBase:
        """A shallow copy of ``td`` with the state normalized (the input is never modified)."""
        work = td.copy()
        if keys.STATE in work.keys(include_nested=True):
            state = check_tensor(work, keys.STATE, floating=True, module="StemVLAPolicy")
            work.set(keys.STATE, self.state_normalizer.normalize(state))
        return work

    def encode(self, td: TensorDictBase) -> TensorDictBase:
        """Run encoders and backbone on a shallow copy; returns it with ``("latent", *)`` written."""
        return self.encoder(self._prepare(td))

    def forward(self, td: TensorDictBase, **actor_kwargs: Any) -> TensorDictBase:
        """Inference: latents -> actor -> un-normalized ``("vla_action","chunk")`` written into ``td``."""
        work = self.actor(self.encode(td), **actor_kwargs)
        chunk = self.action_normalizer.unnormalize(work.get(keys.ACTION_CHUNK))
        td.set(keys.ACTION_CHUNK, chunk)
        for key in (keys.ACTION_CHAIN, keys.ACTION_CHAIN_LOG_PROB, keys.ACTION_NOISE):
            if key in work.keys(include_nested=True):
                td.set(key, work.get(key))
        return td

    def forward_train(
        self, td: TensorDictBase, *, geometry_target_key: NestedKey = keys.TARGET_FUTURE_GEOMETRY
    ) -> TensorDictBase:
        """Training path on a shallow copy: normalized state and target chunk, latents, head predictions,
        and the FSGWP label (computed by the frozen geometry encoder when not cached)."""
        work = self.encode(td)
        if keys.ACTION_CHUNK in work.keys(include_nested=True):
            work.set(keys.ACTION_CHUNK, self.action_normalizer.normalize(work.get(keys.ACTION_CHUNK).float()))
        if self.geometry_head is not None:
            self.geometry_head(work)
            if geometry_target_key not in work.keys(include_nested=True):
                if self.geometry_encoder is None or keys.TARGET_FUTURE_IMAGE not in work.keys(
                    include_nested=True
                ):
                    raise KeyError(
                        f"StemVLAPolicy: FSGWP needs {geometry_target_key!r} (cached features of frame t+n) or "
                        f"{keys.TARGET_FUTURE_IMAGE!r} plus a geometry encoder to compute it"
                    )
                with torch.no_grad():
                    work.set(geometry_target_key, self.geometry_encoder(work.get(keys.TARGET_FUTURE_IMAGE)))
        if self.image_head is not None:
            self.image_head(work)
        return work

    # ------------------------------------------------------------------ helpers
    def with_actor(self, actor: TensorDictModuleBase) -> StemVLAPolicy:
        """A copy of this policy that shares every block but uses ``actor``."""
        new = copy.copy(self)
        new._modules = dict(self._modules)
        new._modules["actor"] = actor
        return new

    def set_normalizers(self, action: Normalizer, state: Normalizer) -> None:
        self.action_normalizer = action
        self.state_normalizer = state

    def compile_nets(self, **compile_kwargs: Any) -> StemVLAPolicy:
        """``torch.compile`` each block's tensor-level network in place (``nn.Module.compile``).

        The TensorDict glue (key routing, checks) stays eager, so there are no graph breaks inside
        the compiled parts, and the state-dict keys do not change (checkpoints load either way). The
        first steps pay the compilation (~100 s for `small` on 2 cores). Measured on these CPUs it does
        not speed up `small` training (``bench/train_throughput.py --graph eager compiled``,
        docs/training.md); it is there for GPUs and larger presets.

        Example:
            >>> p = make_stemvla("tiny").compile_nets()  # doctest: +SKIP
        """
        for net in self.tensor_nets():
            net.compile(**compile_kwargs)
        return self

    def tensor_nets(self) -> list[nn.Module]:
        """The plain ``nn.Module`` networks inside the TensorDict blocks, actor and heads."""
        nets: list[nn.Module] = []
        for block in self.encoder.module:
            nets += list(block.children())
        nets += list(self.actor.children())
        for head in (self.geometry_head, self.image_head):
            if head is not None:
                nets += list(head.children())
        return nets

    def parameter_counts(self) -> dict[str, tuple[int, int]]:
        """``{block: (trainable, frozen)}`` parameter counts."""
        blocks: dict[str, nn.Module | None] = {
            name: mod for name, mod in self.encoder.named_children() if isinstance(mod, nn.Module)
        }
        named = {}
        for mod in self.encoder.module:
            named[_block_name(mod)] = mod
        named["fsgwp"] = self.geometry_head
        named["pixel_head"] = self.image_head
        named["actor"] = self.actor
        del blocks
        out = {}
        for name, mod in named.items():
            if mod is None:
                continue
            trainable = sum(p.numel() for p in mod.parameters() if p.requires_grad)
            frozen = sum(p.numel() for p in mod.parameters() if not p.requires_grad)
            out[name] = (trainable, frozen)
        return out


def _block_name(mod: nn.Module) -> str:
    return {
        HistoryEncoder: "history_encoder",
        TextEncoder: "text_encoder",
        StateEncoder: "state_encoder",
        ImageEncoder: "image_encoder",
        StemBackbone: "backbone",
    }.get(type(mod), type(mod).__name__)


def build_geometry_encoder(
    cfg: StemVLAConfig, *, device: torch.device | str | None = None
) -> VGGTFeatureEncoder:
    """The frozen VGGT feature encoder of a config (pretrained weights when ``geometry.pretrained``)."""
    g = cfg.geometry
    if g.pretrained is not None and str(device) != "meta":
        aggregator = VGGTAggregator.from_pretrained(g.pretrained, config=g.aggregator)
    else:
        with torch.device(device or "cpu"):
            aggregator = VGGTAggregator(g.aggregator)
    return VGGTFeatureEncoder(
        aggregator, image_size=g.image_size, layers=g.layers, reduce=g.reduce, pool=g.pool
    )


def build_stemvla(cfg: StemVLAConfig, *, device: torch.device | str | None = None) -> StemVLAPolicy:
    """Build a :class:`StemVLAPolicy` from a config. ``device="meta"`` builds without memory or
    weights (parameter counts of the ``paper`` preset on any machine)."""
    cfg = resolve_config(cfg)
    meta = str(device) == "meta"

    def maybe_pretrained(sub: Any) -> Any:
        return dataclasses.replace(sub, pretrained=None) if meta else sub

    geometry_encoder = None
    if cfg.use_history or cfg.use_fsgwp:
        geometry_encoder = build_geometry_encoder(cfg, device=device)
        cfg.video_former.in_dim = geometry_encoder.out_dim
    with torch.device(device or "cpu"):
        blocks: list[TensorDictModuleBase] = []
        if cfg.use_history:
            blocks.append(HistoryEncoder(cfg.video_former, geometry_encoder))
        blocks.append(TextEncoder(maybe_pretrained(cfg.text)))
        blocks.append(StateEncoder(cfg.state))
        blocks.append(ImageEncoder(maybe_pretrained(cfg.image)))
        blocks.append(
            StemBackbone(cfg.backbone, history_key=keys.TOKENS_HISTORY if cfg.use_history else None)
        )
        encoder = TensorDictSequential(*blocks)
        geometry_head = (
            FutureGeometryHead(cfg.fsgwp, geometry_encoder.num_tokens, geometry_encoder.out_dim)
            if cfg.use_fsgwp
            else None
        )
        image_head = (
            FutureImageHead(cfg.pixel_head.decoder, cfg.pixel_head.image_size, cfg.pixel_head.patch_size)
            if cfg.use_pixel_head
            else None
        )
        actor_cls = DiTActor if cfg.actor.kind == "dit" else FlowMatchingActor
        actor_kwargs: dict[str, Any] = dict(
            hidden_dim=cfg.actor.hidden_dim,
            depth=cfg.actor.depth,
            num_heads=cfg.actor.num_heads,
            num_inference_steps=cfg.actor.num_inference_steps,
            clip_sample=cfg.actor.clip_sample,
        )
        if actor_cls is DiTActor:
            actor_kwargs["num_train_steps"] = cfg.actor.num_train_steps
        actor = actor_cls(
            cfg.hidden_size, cfg.chunk_size, cfg.action_dim, cfg.backbone.num_action_queries, **actor_kwargs
        )
        action_norm = identity_normalizer(cfg.action_dim)
        state_norm = identity_normalizer(cfg.state_dim)
    return StemVLAPolicy(
        encoder,
        actor,
        geometry_head=geometry_head,
        image_head=image_head,
        geometry_encoder=geometry_encoder if cfg.use_fsgwp else None,
        action_normalizer=action_norm,
        state_normalizer=state_norm,
        config=cfg,
    )
