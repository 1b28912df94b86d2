"""The StemVLA policy's configuration and its three presets ``tiny``, ``small`` and ``paper``.

A :class:`StemVLAConfig` holds one config per block (the blocks' own dataclasses, from
:mod:`stemvla.modules`) plus the ablation switches. Presets are plain functions; :func:`model_config`
applies dotted overrides (``"backbone.num_layers": 2``) and the top-level shortcuts (``actor="flow"``,
``use_history=False``, ``chunk_size=8`` ...); :func:`resolve_config` derives the sizes that must agree.
This module imports no modeling code.

Example:
    >>> cfg = model_config("tiny", actor="flow", use_fsgwp=False)
    >>> cfg.actor.kind, cfg.use_fsgwp
    ('flow', False)
    >>> model_config("tiny", **{"backbone.num_layers": 3}).backbone.num_layers
    3
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass, field
from typing import Any

from stemvla.modules.backbone import StemBackboneConfig
from stemvla.modules.heads import ForesightDecoderConfig
from stemvla.modules.image_encoder import ImageEncoderConfig
from stemvla.modules.state_encoder import StateEncoderConfig
from stemvla.modules.text_encoder import TextEncoderConfig
from stemvla.modules.vggt import DinoV2Config, VGGTAggregatorConfig
from stemvla.modules.video_former import VideoFormerConfig


@dataclass
class GeometryConfig:
    """The frozen per-frame VGGT feature encoder (history inputs and FSGWP targets)."""

    aggregator: VGGTAggregatorConfig = field(default_factory=VGGTAggregatorConfig.tiny)
    """Sizes of the VGGT aggregator."""
    pretrained: str | None = None
    """A VGGT-1B model.pt / safetensors / dir / hub id (none: random init, frozen)."""
    image_size: int = 28
    """Frame size the aggregator sees, a multiple of 14 (LIBERO frames are resized to it)."""
    layers: tuple[int, ...] | None = None
    """Aggregator layers read (none: the DPT layers (4, 11, 17, 23) clipped to its depth)."""
    reduce: str = "mean"
    """How the requested layers are combined: concat | mean | last."""
    pool: int = 1
    """Average-pool the patch grid by this factor (smaller caches)."""


@dataclass
class ActorConfig:
    """The action head: ``kind`` is ``"dit"`` (diffusion, DDIM) or ``"flow"`` (flow matching, Euler)."""

    kind: str = "dit"
    """``dit`` (diffusion, DDIM) or ``flow`` (flow matching, Euler)."""
    hidden_dim: int = 64
    """Width of the head's transformer."""
    depth: int = 2
    """Transformer blocks of the head."""
    num_heads: int = 4
    """Attention heads of the head."""
    num_train_steps: int = 100
    """DiT: diffusion steps of the training schedule."""
    num_inference_steps: int = 10
    """Denoising (DiT) or Euler (flow) steps per predicted chunk."""
    clip_sample: float | None = 1.5
    """Clamp of the predicted clean action at each step (none: no clamp)."""


@dataclass
class PixelHeadConfig:
    """The future-frame pixel head (training only)."""

    image_size: int = 32
    """Size of the predicted future frame."""
    patch_size: int = 8
    """Patch size of the predicted frame."""
    decoder: ForesightDecoderConfig = field(default_factory=ForesightDecoderConfig)
    """Sizes of its decoder."""


@dataclass
class StemVLAConfig:
    """Everything :func:`stemvla.policy.build_stemvla` needs to build a policy."""

    preset: str = "tiny"
    """The preset this config started from."""
    hidden_size: int = 64
    """Token width D of every block (resolve_config makes the blocks agree)."""
    action_dim: int = 7
    """Action dimensions (LIBERO: 6 arm + gripper)."""
    state_dim: int = 8
    """Robot state dimensions (eef pos, axis-angle, 2 gripper joints)."""
    chunk_size: int = 8
    """Actions per predicted chunk (n)."""
    history_len: int = 4
    """History frames T of the 4D history encoder."""
    camera_size: int = 128
    """Env / dataset frame size."""
    use_history: bool = True
    """Ablation switch: the 4D history tokens."""
    use_fsgwp: bool = True
    """Ablation switch: the FSGWP future-geometry head and loss."""
    use_pixel_head: bool = True
    """The future-pixel head and loss."""
    image: ImageEncoderConfig = field(default_factory=ImageEncoderConfig)
    """Image encoder (MAE ViT + resampler)."""
    text: TextEncoderConfig = field(default_factory=TextEncoderConfig)
    """Instruction encoder (CLIP text)."""
    state: StateEncoderConfig = field(default_factory=StateEncoderConfig)
    """Robot-state encoder."""
    geometry: GeometryConfig = field(default_factory=GeometryConfig)
    """Frozen VGGT geometry features."""
    video_former: VideoFormerConfig = field(default_factory=VideoFormerConfig)
    """VideoFormer over the history features."""
    backbone: StemBackboneConfig = field(default_factory=StemBackboneConfig)
    """GPT-2 backbone and its queries."""
    fsgwp: ForesightDecoderConfig = field(default_factory=ForesightDecoderConfig)
    """FSGWP decoder."""
    pixel_head: PixelHeadConfig = field(default_factory=PixelHeadConfig)
    """Future-pixel head."""
    actor: ActorConfig = field(default_factory=ActorConfig)
    """Action head."""

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> StemVLAConfig:
        """Inverse of :meth:`to_dict` (used to rebuild a policy from a checkpoint's ``config.json``)."""
        return _from_dict(cls, data)


def _from_dict(cls: type, data: dict[str, Any]) -> Any:
    kwargs = {}
    hints = {f.name: f for f in dataclasses.fields(cls)}
    for name, value in data.items():
        if name not in hints:
            raise KeyError(f"{cls.__name__}: unknown config field {name!r}")
        default = getattr(cls(), name) if _default_constructible(cls) else None
        if dataclasses.is_dataclass(default) and isinstance(value, dict):
            value = _from_dict(type(default), value)
        elif isinstance(value, list) and isinstance(default, tuple | type(None)):
            value = tuple(value)
        kwargs[name] = value
    return cls(**kwargs)


def _default_constructible(cls: type) -> bool:
    try:
        cls()
    except TypeError:
        return False
    return True


def _tiny() -> StemVLAConfig:
    d = 32
    return StemVLAConfig(
        preset="tiny",
        hidden_size=d,
        chunk_size=4,
        history_len=2,
        camera_size=32,
        image=ImageEncoderConfig(
            out_dim=d,
            image_size=32,
            patch_size=16,
            hidden_size=32,
            num_layers=1,
            num_heads=2,
            intermediate_size=64,
            num_latents=2,
            resampler_depth=1,
            resampler_heads=2,
            resampler_dim_head=16,
        ),
        text=TextEncoderConfig(
            out_dim=d, hidden_size=32, num_layers=1, num_heads=2, intermediate_size=64, max_length=32
        ),
        state=StateEncoderConfig(out_dim=d, token_dim=16, heads=2, mlp_hidden=32),
        geometry=GeometryConfig(
            aggregator=VGGTAggregatorConfig.tiny(
                embed_dim=16, num_heads=2, depth=2, patch_embed=DinoV2Config(depth=1, num_heads=2)
            ),
            image_size=28,
        ),
        video_former=VideoFormerConfig(
            in_dim=32, dim=d, depth=1, heads=2, dim_head=16, latents_per_frame=2, max_frames=8
        ),
        backbone=StemBackboneConfig(
            hidden_size=d,
            num_layers=2,
            num_heads=2,
            num_action_queries=2,
            history_tokens_per_frame=2,
            max_positions=128,
        ),
        fsgwp=ForesightDecoderConfig(hidden_size=d, width=32, depth=1, num_heads=2),
        pixel_head=PixelHeadConfig(
            image_size=16,
            patch_size=8,
            decoder=ForesightDecoderConfig(hidden_size=d, width=32, depth=1, num_heads=2),
        ),
        actor=ActorConfig(hidden_dim=32, depth=1, num_heads=2),
    )


def _small() -> StemVLAConfig:
    """Trainable on 2 CPU cores. No pretrained weights can be fetched here, so the image and text
    encoders are small random-init models that *train*; VGGT is a small random-init aggregator kept
    frozen (its features act as a fixed random 3-D-aware projection; the paper uses VGGT-1B)."""
    d = 128
    return StemVLAConfig(
        preset="small",
        hidden_size=d,
        chunk_size=8,
        history_len=4,
        camera_size=128,
        image=ImageEncoderConfig(
            out_dim=d,
            image_size=128,
            patch_size=16,
            hidden_size=128,
            num_layers=4,
            num_heads=4,
            intermediate_size=384,
            num_latents=8,
            resampler_depth=1,
            resampler_heads=4,
            resampler_dim_head=32,
            trainable=True,
        ),
        text=TextEncoderConfig(
            out_dim=d, hidden_size=64, num_layers=2, num_heads=2, intermediate_size=128, max_length=64
        ),
        state=StateEncoderConfig(out_dim=d, token_dim=32, heads=2, mlp_hidden=128),
        geometry=GeometryConfig(
            aggregator=VGGTAggregatorConfig.tiny(
                embed_dim=64, num_heads=4, depth=4, patch_embed=DinoV2Config(depth=2, num_heads=4)
            ),
            image_size=126,
            pool=3,
        ),
        video_former=VideoFormerConfig(
            in_dim=128, dim=d, depth=2, heads=4, dim_head=32, latents_per_frame=4, max_frames=16
        ),
        backbone=StemBackboneConfig(
            hidden_size=d,
            num_layers=4,
            num_heads=4,
            num_action_queries=2,
            history_tokens_per_frame=4,
            max_positions=256,
        ),
        fsgwp=ForesightDecoderConfig(hidden_size=d, width=128, depth=1, num_heads=4),
        pixel_head=PixelHeadConfig(
            image_size=32,
            patch_size=8,
            decoder=ForesightDecoderConfig(hidden_size=d, width=128, depth=1, num_heads=4),
        ),
        actor=ActorConfig(hidden_dim=128, depth=3, num_heads=4),
    )


def _paper() -> StemVLAConfig:
    """The published design with pretrained parts: VGGT-1B (frozen), MAE ViT-B/16 (frozen), CLIP
    ViT-B/32 text (frozen), a GPT-2 backbone, a DiT-B head. Sizes the paper does not state follow
    DreamVLA, its closest public relative (GPT-2 1024 x 24, 16 resampler latents); see docs/presets.md."""
    d = 1024
    return StemVLAConfig(
        preset="paper",
        hidden_size=d,
        chunk_size=8,
        history_len=4,
        camera_size=128,
        image=ImageEncoderConfig(
            out_dim=d,
            pretrained="facebook/vit-mae-base",
            trainable=False,
            image_size=224,
            num_latents=16,
            resampler_depth=3,
            resampler_heads=8,
            resampler_dim_head=64,
        ),
        text=TextEncoderConfig(
            out_dim=d,
            pretrained="openai/clip-vit-base-patch32",
            trainable=False,
            vocab_size=49408,
            max_length=77,
        ),
        state=StateEncoderConfig(out_dim=d, token_dim=128, heads=4, mlp_hidden=1024),
        geometry=GeometryConfig(
            aggregator=VGGTAggregatorConfig.vggt_1b(),
            pretrained="facebook/VGGT-1B",
            image_size=224,
            layers=(4, 11, 17, 23),
            reduce="mean",
            pool=2,
        ),
        video_former=VideoFormerConfig(
            in_dim=2048, dim=d, depth=6, heads=8, dim_head=64, latents_per_frame=8, max_frames=16
        ),
        backbone=StemBackboneConfig(
            hidden_size=d,
            num_layers=24,
            num_heads=16,
            num_action_queries=1,
            history_tokens_per_frame=8,
            max_positions=512,
        ),
        fsgwp=ForesightDecoderConfig(hidden_size=d, width=512, depth=2, num_heads=16),
        pixel_head=PixelHeadConfig(
            image_size=128,
            patch_size=16,
            decoder=ForesightDecoderConfig(hidden_size=d, width=512, depth=2, num_heads=16),
        ),
        actor=ActorConfig(hidden_dim=768, depth=12, num_heads=12),
    )


PRESETS = {"tiny": _tiny, "small": _small, "paper": _paper}

# Short model keys and the fields they set (model.actor=flow sets actor.kind).
SHORTCUTS = {
    "actor": "actor.kind",
    "hidden": "hidden_size",
}


def model_config(preset: str | StemVLAConfig = "tiny", **overrides: Any) -> StemVLAConfig:
    """A preset (or a copy of ``preset``, which is not modified) with overrides applied (see the
    module docstring)."""
    if isinstance(preset, StemVLAConfig):
        cfg = copy.deepcopy(preset)
    else:
        if preset not in PRESETS:
            raise ValueError(f"unknown preset {preset!r}; choose one of {sorted(PRESETS)}")
        cfg = PRESETS[preset]()
    for key, value in overrides.items():
        apply_override(cfg, SHORTCUTS.get(key, key), value)
    return cfg


def apply_override(cfg: Any, dotted: str, value: Any) -> None:
    """Set ``cfg.a.b.c = value`` for ``dotted = "a.b.c"``, with a clear error for unknown fields."""
    parts = dotted.split(".")
    target = cfg
    for i, part in enumerate(parts):
        names = [f.name for f in dataclasses.fields(target)]
        if part not in names:
            where = ".".join(parts[:i]) or type(cfg).__name__
            raise KeyError(f"unknown config key {dotted!r}: {where} has no field {part!r}; fields: {names}")
        if i == len(parts) - 1:
            setattr(target, part, value)
        else:
            target = getattr(target, part)


def resolve_config(cfg: StemVLAConfig) -> StemVLAConfig:
    """A copy with the derived sizes made consistent (every token width = ``hidden_size``, queries =
    latents ...); the input is not modified.

    Example:
        >>> cfg = model_config("tiny", hidden_size=48)
        >>> resolve_config(cfg).backbone.hidden_size, cfg.backbone.hidden_size
        (48, 32)
    """
    cfg = copy.deepcopy(cfg)
    d = cfg.hidden_size
    cfg.image.out_dim = d
    cfg.text.out_dim = d
    cfg.state.out_dim = d
    cfg.state.state_dim = cfg.state_dim
    cfg.video_former.dim = d
    cfg.video_former.max_frames = max(cfg.video_former.max_frames, cfg.history_len)
    cfg.backbone.hidden_size = d
    cfg.backbone.history_tokens_per_frame = cfg.video_former.latents_per_frame
    cfg.fsgwp.hidden_size = d
    cfg.pixel_head.decoder.hidden_size = d
    if cfg.actor.kind not in ("dit", "flow"):
        raise ValueError(f"actor must be 'dit' or 'flow', got {cfg.actor.kind!r}")
    return cfg
