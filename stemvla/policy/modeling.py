"""The assembled StemVLA policy, :class:`StemVLAPolicy`, and :func:`build_stemvla` (config -> policy).

:class:`StemVLAPolicy` is a thin class over two :class:`~tensordict.nn.TensorDictSequential` chains:

* ``encoder``: history encoder (optional), text, state and image encoders, then the GPT-2 backbone;
* ``heads``: FSGWP and the pixel head (training only, each optional);

plus the ``actor`` (DiT or flow matching, or any module that reads ``("latent","action")`` and
writes ``("vla_action","chunk")``). ``policy(td)`` is the inference path (no heads) and writes the
un-normalized chunk; :meth:`StemVLAPolicy.forward_train` is the training path used by
:class:`~stemvla.objectives.StemVLALoss`. A trained policy is an artifact: ``save_pretrained(dir)``,
``StemVLAPolicy.from_pretrained(dir_or_hub_id)`` and ``push_to_hub`` (``huggingface_hub``'s
``ModelHubMixin``; the files are listed in :mod:`stemvla.policy.pretrained`).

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
import json
from pathlib import Path
from typing import Any

import torch
from huggingface_hub import ModelHubMixin
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey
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
from stemvla.modules.vggt import VGGTAggregator, VGGTFeaturesNet
from stemvla.normalize import Normalizer, identity_normalizer
from stemvla.policy.config import StemVLAConfig, resolve_config
from stemvla.policy.pretrained import (
    CONFIG_FILE,
    MODEL_CARD,
    WEIGHTS_FILE,
    image_encoder_from_dir,
    resolve_pretrained_dir,
    save_encoder_parts,
    text_encoder_from_dir,
)


class StemVLAPolicy(
    TensorDictModuleBase,
    ModelHubMixin,
    library_name="stemvla",
    model_card_template=MODEL_CARD,
    license="mit",
    paper_url="https://arxiv.org/abs/2602.23721",
    tags=["robotics", "vision-language-action", "libero", "torchrl"],
):
    """StemVLA: encoders + GPT-2 backbone + foresight heads (training) + action head.

    Args:
        encoder: TensorDictSequential ending in the backbone (writes the two latents).
        actor: reads ``("latent","action")``, writes ``("vla_action","chunk")`` (normalized units).
        geometry_head, image_head: optional training heads.
        geometry_encoder: frozen per-frame feature encoder that labels FSGWP targets when the batch has
            no cached ``("target","future_geometry")``.
        action_normalizer, state_normalizer: :class:`~stemvla.normalize.Normalizer` (identity if None).
        config: the :class:`StemVLAConfig` it was built from (saved with checkpoints).

    Example (save and reload; the same seed gives the same actions):
        >>> import tempfile
        >>> from stemvla.policy import make_stemvla
        >>> from stemvla.synthetic import synthetic_batch
        >>> policy = make_stemvla("tiny").eval()
        >>> path = tempfile.mkdtemp()
        >>> policy.save_pretrained(path)
        >>> loaded = StemVLAPolicy.from_pretrained(path).eval()
        >>> td = synthetic_batch(policy.config, batch_size=2)
        >>> bool((policy(td.clone(), seed=0)["vla_action", "chunk"]
        ...       == loaded(td.clone(), seed=0)["vla_action", "chunk"]).all())
        True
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

    # ------------------------------------------------------------------ artifact
    def _save_pretrained(self, save_directory: Path) -> None:
        """``config.json`` (flat), ``model.safetensors`` and the pretrained encoders' architectures
        (called by ``save_pretrained`` and ``push_to_hub``)."""
        from safetensors.torch import save_model

        if self.config is None:
            raise ValueError("save_pretrained: this policy has no config (build it with make_stemvla)")
        expected = DiTActor if self.config.actor.kind == "dit" else FlowMatchingActor
        if type(self.actor) is not expected:
            raise ValueError(
                f"save_pretrained: the actor is a {type(self.actor).__name__} but the config says "
                f"actor.kind={self.config.actor.kind!r}; from_pretrained could not rebuild it"
            )
        save_directory = Path(save_directory)
        save_directory.mkdir(parents=True, exist_ok=True)
        (save_directory / CONFIG_FILE).write_text(json.dumps(self.config.to_dict(), indent=1) + "\n")
        modes = {"action_norm": self.action_normalizer.mode, "state_norm": self.state_normalizer.mode}
        save_model(self, str(save_directory / WEIGHTS_FILE), metadata=modes)
        save_encoder_parts(save_directory, self._block(TextEncoder), self._block(ImageEncoder))

    @classmethod
    def from_pretrained(
        cls,
        pretrained_model_name_or_path: str | Path,
        *,
        force_download: bool = False,
        token: str | bool | None = None,
        cache_dir: str | Path | None = None,
        local_files_only: bool = False,
        revision: str | None = None,
        config: StemVLAConfig | None = None,
        device: torch.device | str = "cpu",
    ) -> StemVLAPolicy:
        """Load a policy saved with :meth:`save_pretrained` from a local directory or a hub repo id.

        The blocks of ``config.json`` (or of ``config``) are built with random-init stand-ins for
        every pretrained part, then ``model.safetensors`` is loaded strictly, so nothing pretrained
        is fetched. Hub ids go through ``huggingface_hub.snapshot_download`` (``HF_HUB_OFFLINE=1``
        reads the HF cache only). The mixin's own ``from_pretrained`` would pass config fields to
        ``__init__``, which takes blocks, hence this override.
        """
        return cls._from_pretrained(
            model_id=str(pretrained_model_name_or_path),
            revision=revision,
            cache_dir=cache_dir,
            force_download=force_download,
            local_files_only=local_files_only,
            token=token,
            config=config,
            device=device,
        )

    @classmethod
    def _from_pretrained(
        cls,
        *,
        model_id: str,
        revision: str | None = None,
        cache_dir: str | Path | None = None,
        force_download: bool = False,
        local_files_only: bool = False,
        token: str | bool | None = None,
        config: StemVLAConfig | None = None,
        device: torch.device | str = "cpu",
    ) -> StemVLAPolicy:
        from safetensors import safe_open
        from safetensors.torch import load_model

        root = resolve_pretrained_dir(
            model_id,
            revision=revision,
            cache_dir=cache_dir,
            force_download=force_download,
            local_files_only=local_files_only,
            token=token,
        )
        if not isinstance(config, StemVLAConfig):
            config = StemVLAConfig.from_dict(json.loads((root / CONFIG_FILE).read_text()))
        policy = build_stemvla(config, load_pretrained=False, parts_dir=root)
        load_model(policy, str(root / WEIGHTS_FILE), strict=True)
        with safe_open(str(root / WEIGHTS_FILE), framework="pt") as f:
            modes = f.metadata() or {}
        policy.action_normalizer.mode = modes.get("action_norm", policy.action_normalizer.mode)
        policy.state_normalizer.mode = modes.get("state_norm", policy.state_normalizer.mode)
        return policy.to(device)

    def _block(self, kind: type) -> Any:
        return next((m for m in self.encoder.module if isinstance(m, kind)), None)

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
    cfg: StemVLAConfig, *, device: torch.device | str | None = None, load_pretrained: bool = True
) -> VGGTFeaturesNet:
    """The frozen VGGT feature encoder of a config: pretrained weights when ``geometry.pretrained``
    (unless ``load_pretrained=False``: random init of the same architecture)."""
    g = cfg.geometry
    if g.pretrained is not None and load_pretrained and str(device) != "meta":
        aggregator = VGGTAggregator.from_pretrained(g.pretrained, config=g.aggregator)
    else:
        with torch.device(device or "cpu"):
            aggregator = VGGTAggregator(g.aggregator)
    return VGGTFeaturesNet(aggregator, image_size=g.image_size, layers=g.layers, reduce=g.reduce, pool=g.pool)


def build_stemvla(
    cfg: StemVLAConfig,
    *,
    device: torch.device | str | None = None,
    load_pretrained: bool = True,
    parts_dir: str | Path | None = None,
) -> StemVLAPolicy:
    """Build a :class:`StemVLAPolicy` from a config (which is not modified).

    ``device="meta"`` builds without memory or weights (parameter counts of the ``paper`` preset on
    any machine). ``load_pretrained=False`` builds the parts the config names as pretrained with
    random init instead, VGGT from its config and the text and image encoders from the architectures
    saved in ``parts_dir`` (a :meth:`StemVLAPolicy.save_pretrained` directory): what
    :meth:`StemVLAPolicy.from_pretrained` loads the saved weights into.

    Example:
        >>> from stemvla.policy.config import model_config
        >>> build_stemvla(model_config("tiny"), device="meta").actor.net.out.weight.device
        device(type='meta')
    """
    cfg = resolve_config(cfg)
    meta = str(device) == "meta"

    def maybe_pretrained(sub: Any) -> Any:
        return dataclasses.replace(sub, pretrained=None) if meta else sub

    geometry_encoder = None
    if cfg.use_history or cfg.use_fsgwp:
        geometry_encoder = build_geometry_encoder(cfg, device=device, load_pretrained=load_pretrained)
        cfg.video_former.in_dim = geometry_encoder.out_dim
    with torch.device(device or "cpu"):
        blocks: list[TensorDictModuleBase] = []
        if cfg.use_history:
            blocks.append(HistoryEncoder(cfg.video_former, geometry_encoder))
        if load_pretrained or meta:
            blocks.append(TextEncoder(maybe_pretrained(cfg.text)))
        else:
            blocks.append(text_encoder_from_dir(cfg.text, parts_dir))
        blocks.append(StateEncoder(cfg.state))
        if load_pretrained or meta:
            blocks.append(ImageEncoder(maybe_pretrained(cfg.image)))
        else:
            blocks.append(image_encoder_from_dir(cfg.image, parts_dir))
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
