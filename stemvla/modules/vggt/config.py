"""Sizes of the VGGT Aggregator and of its DINOv2 patch embed, and their reading from fixture JSONs.

Example:
    >>> VGGTAggregatorConfig.tiny().patch_embed.depth
    1
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

DPT_LAYERS = (4, 11, 17, 23)  # the layers VGGT's DPT heads read; layer 23 also feeds the camera head


@dataclass
class DinoV2Config:
    """The DINOv2 ViT/14-with-registers used as patch embed (defaults: ViT-L/14-reg, as in VGGT-1B).

    Its width, image size and patch size are the aggregator's (``embed_dim`` here is only a
    cross-check); ``num_register_tokens=None`` takes the aggregator's count, as the reference does.

    Attributes:
        depth: number of transformer blocks of the ViT.
        num_heads: attention heads per ViT block (must divide the aggregator's ``embed_dim``).
        mlp_ratio: hidden width of each block's MLP as a multiple of the width.
        num_register_tokens: register tokens of the ViT; ``None`` takes the aggregator's
            ``num_register_tokens``.
        qkv_bias: bias on the attention's query/key/value projection.
        proj_bias: bias on the attention's output projection.
        ffn_bias: biases on both linears of the MLP.
        layernorm_eps: epsilon of every LayerNorm of the ViT.
        init_values: initial value of the LayerScale residual gains.
        interpolate_antialias: antialias the bicubic resize of the position embedding.
        interpolate_offset: added to the target grid size when resizing the position embedding
            (``0`` resizes to the exact grid).
        embed_dim: expected ViT width; ``None`` takes the aggregator's ``embed_dim`` (any other value
            must equal it).
    """

    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_register_tokens: int | None = None
    qkv_bias: bool = True
    proj_bias: bool = True
    ffn_bias: bool = True
    layernorm_eps: float = 1e-6
    init_values: float = 1.0
    interpolate_antialias: bool = True
    interpolate_offset: float = 0.0
    embed_dim: int | None = None


@dataclass
class VGGTAggregatorConfig:
    """Sizes of the VGGT Aggregator; the defaults are the released VGGT-1B.

    Attributes:
        img_size: image side the patch embed's position embedding is laid out for (other sizes
            resize it).
        patch_size: side of a square patch in pixels.
        embed_dim: token width ``C`` (each output layer has ``2C`` channels).
        depth: number of frame blocks, and of global blocks.
        num_heads: attention heads per aggregator block.
        mlp_ratio: hidden width of each block's MLP as a multiple of ``embed_dim``.
        num_register_tokens: register tokens per frame after the camera token.
        qkv_bias: bias on the attention's query/key/value projection.
        proj_bias: bias on the attention's output projection.
        ffn_bias: biases on both linears of the MLP.
        qk_norm: per-head LayerNorm on queries and keys.
        rope_freq: base frequency of the 2-D rotary position embedding.
        init_values: initial value of the LayerScale residual gains.
        layernorm_eps: epsilon of every LayerNorm of the aggregator blocks.
        aa_order: order of the two attention kinds within a group, ``("frame", "global")``.
        aa_block_size: consecutive blocks of one kind before switching to the other.
        default_layers: layers returned when none are asked for (clipped to ``depth - 1``).
        patch_embed: the DINOv2 patch embed (:class:`DinoV2Config` or a dict of its fields).

    Example:
        >>> cfg = VGGTAggregatorConfig()
        >>> cfg.embed_dim, cfg.depth, cfg.patch_embed.depth, cfg.patch_start_idx
        (1024, 24, 24, 5)
    """

    img_size: int = 518
    patch_size: int = 14
    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_register_tokens: int = 4
    qkv_bias: bool = True
    proj_bias: bool = True
    ffn_bias: bool = True
    qk_norm: bool = True
    rope_freq: float = 100.0
    init_values: float = 0.01
    layernorm_eps: float = 1e-5
    aa_order: tuple[str, ...] = ("frame", "global")
    aa_block_size: int = 1
    default_layers: tuple[int, ...] = DPT_LAYERS
    patch_embed: DinoV2Config = field(default_factory=DinoV2Config)

    def __post_init__(self) -> None:
        self.aa_order = tuple(self.aa_order)
        self.default_layers = tuple(int(i) for i in self.default_layers)
        if isinstance(self.patch_embed, Mapping):
            self.patch_embed = DinoV2Config(**self.patch_embed)
        self.validate()

    @property
    def head_dim(self) -> int:
        return self.embed_dim // self.num_heads

    @property
    def dino_register_tokens(self) -> int:
        """Register tokens of the DINOv2 patch embed."""
        n = self.patch_embed.num_register_tokens
        return self.num_register_tokens if n is None else n

    @property
    def patch_start_idx(self) -> int:
        """Index of the first patch token: 1 camera token plus the register tokens."""
        return 1 + self.num_register_tokens

    def validate(self) -> None:
        """Raise ``ValueError`` on an inconsistent configuration."""
        checks = [
            (self.embed_dim % self.num_heads == 0, "embed_dim must be divisible by num_heads"),
            (self.head_dim % 4 == 0, "head_dim must be a multiple of 4 (2-D RoPE, rotate-half)"),
            (self.embed_dim % self.patch_embed.num_heads == 0, "embed_dim % patch_embed.num_heads != 0"),
            (self.img_size % self.patch_size == 0, "img_size must be a multiple of patch_size"),
            (sorted(self.aa_order) == ["frame", "global"], "aa_order must order 'frame' and 'global'"),
            (self.aa_block_size >= 1 and self.depth % self.aa_block_size == 0, "depth % aa_block_size"),
            (self.patch_embed.embed_dim in (None, self.embed_dim), "DINOv2 width must equal embed_dim"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(f"VGGTAggregatorConfig: {msg} (config: {self})")

    @classmethod
    def vggt_1b(cls) -> VGGTAggregatorConfig:
        """The released VGGT-1B aggregator (the defaults)."""
        return cls()

    @classmethod
    def tiny(cls, **overrides: Any) -> VGGTAggregatorConfig:
        """A few-KB random-init config for CPU tests (not the size of any fixture).

        Example:
            >>> VGGTAggregatorConfig.tiny(depth=6).depth
            6
        """
        base = cls(
            img_size=112,
            embed_dim=32,
            depth=3,
            num_heads=2,
            patch_embed=DinoV2Config(depth=1, num_heads=2),
        )
        return replace(base, **overrides)

    @classmethod
    def preset(cls, name: str) -> VGGTAggregatorConfig:
        """``"tiny"`` (CI) or ``"paper"``/``"vggt_1b"`` (the released model)."""
        presets = {"tiny": cls.tiny, "paper": cls.vggt_1b, "vggt_1b": cls.vggt_1b}
        if name not in presets:
            raise ValueError(f"unknown VGGT preset {name!r}; choose one of {sorted(presets)}")
        return presets[name]()

    @classmethod
    def from_fixture(cls, spec: Mapping[str, Any] | str | Path) -> VGGTAggregatorConfig:
        """Build the config described by a reference fixture JSON (``aggregator_kwargs`` +
        ``patch_embed_vit``), given as a path or an already-loaded mapping.

        Example:
            >>> spec = {"aggregator_kwargs": {"img_size": 28, "embed_dim": 16, "depth": 2, "num_heads": 1},
            ...         "patch_embed_vit": {"embed_dim": 16, "depth": 1, "num_heads": 1}}
            >>> VGGTAggregatorConfig.from_fixture(spec).patch_embed.depth
            1
        """
        if not isinstance(spec, Mapping):
            spec = json.loads(Path(spec).read_text())
        agg = _aggregator_fields(dict(spec["aggregator_kwargs"]))
        vit = dict(spec.get("patch_embed_vit", {}))
        _check_vit_consistency(vit, agg)
        return cls(**agg, patch_embed=DinoV2Config(**_vit_fields(vit)))


_IGNORED_AGG_KEYS = {"patch_embed", "block_fn"}  # the DINOv2 variant is given by patch_embed_vit


def _aggregator_fields(kwargs: dict[str, Any]) -> dict[str, Any]:
    """Map the reference ``Aggregator(**kwargs)`` names onto config fields."""
    if kwargs.get("block_fn", "Block") != "Block":
        raise ValueError(f"only block_fn='Block' is implemented, got {kwargs['block_fn']!r}")
    known = {f.name for f in fields(VGGTAggregatorConfig)} - {"patch_embed"}
    unknown = set(kwargs) - known - _IGNORED_AGG_KEYS
    if unknown:
        raise ValueError(f"unsupported aggregator kwargs {sorted(unknown)}")
    return {k: v for k, v in kwargs.items() if k in known}


def _vit_fields(vit: Mapping[str, Any]) -> dict[str, Any]:
    """Keep the ``patch_embed_vit`` entries that are DinoV2Config fields."""
    known = {f.name for f in fields(DinoV2Config)}
    return {k: v for k, v in vit.items() if k in known}


def _check_vit_consistency(vit: Mapping[str, Any], agg: Mapping[str, Any]) -> None:
    """Reject fixture DINOv2 settings this implementation does not cover."""
    expected = {
        "img_size": agg.get("img_size", 518),
        "patch_size": agg.get("patch_size", 14),
        "embed_dim": agg.get("embed_dim", 1024),
        "in_chans": 3,
        "ffn_layer": "mlp",
        "qk_norm": False,
        "block_chunks": 0,
    }
    for name, want in expected.items():
        if name in vit and vit[name] != want:
            raise ValueError(f"patch_embed_vit.{name}={vit[name]!r} is not supported (need {want!r})")
