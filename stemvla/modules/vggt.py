"""VGGT Aggregator (the 3-D geometry backbone of VGGT-1B), written from the architecture contract.

Why hand-written: no well-kept library ships the VGGT Aggregator as an importable module (the
reference lives in a research repository that is not packaged, and the hub checkpoint needs that
code). This file rebuilds it from ``shared/reference/vggt/README.md`` so that

* its ``state_dict`` has exactly the keys and shapes of the ``aggregator.*`` part of the released
  VGGT-1B checkpoint, so :meth:`VGGTAggregator.from_pretrained` loads ``model.pt`` strictly;
* it reproduces the reference numbers in float32 (fixtures in ``shared/reference/vggt``).

The pieces, in order: ImageNet normalisation, a DINOv2 ViT/14 with registers as patch embed (its
position embedding resized bicubic + antialias), camera and register tokens (one variant for the
first frame of each sequence, one for the others), then ``depth`` alternating frame/global
attention blocks with QK-norm and 2-D RoPE. Layer ``i`` of the output is
``cat(frame_block_i output, global_block_i output)`` as ``[B, S, P, 2C]``; only the layers asked for
are kept and the forward stops after the last of them.

:class:`VGGTFeatureEncoder` turns frames ``[..., 3, H, W]`` into per-frame patch features (each frame
is its own one-frame scene, so features can be cached), and :class:`VGGTFeatures` wraps it as a
TensorDict module (``("history","image")`` -> ``("history","geometry")``).

Example:
    >>> import torch
    >>> from stemvla.modules.vggt import VGGTAggregator, VGGTAggregatorConfig
    >>> agg = VGGTAggregator(VGGTAggregatorConfig.tiny())
    >>> outs, start = agg(torch.rand(1, 2, 3, 42, 56), layers=(0, 2))
    >>> sorted(outs), outs[2].shape, start
    ([0, 2], torch.Size([1, 2, 17, 64]), 5)
"""

from __future__ import annotations

import contextlib
import json
import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torch.utils.checkpoint import checkpoint

from stemvla import keys
from stemvla._checks import NestedKey, StemVLAInputError, check_tensor, check_value

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
DPT_LAYERS = (4, 11, 17, 23)  # the layers VGGT's DPT heads read; layer 23 also feeds the camera head
HEAD_PREFIXES = ("camera_head.", "depth_head.", "point_head.", "track_head.")
DEFAULT_HUB_ID = "facebook/VGGT-1B"
_FRAME_DTYPES = (torch.uint8, torch.float32, torch.float16, torch.bfloat16, torch.float64)

RopeTables = tuple[torch.Tensor, torch.Tensor]


class VGGTCheckpointError(RuntimeError):
    """Raised when a checkpoint cannot be found, read, or does not match the aggregator."""


# ------------------------------------------------------------------------------------------------
# configuration
# ------------------------------------------------------------------------------------------------


@dataclass
class DinoV2Config:
    """The DINOv2 ViT/14-with-registers used as patch embed (defaults: ViT-L/14-reg, as in VGGT-1B).

    Its width, image size and patch size are the aggregator's (``embed_dim`` here is only a
    cross-check); ``num_register_tokens=None`` takes the aggregator's count, as the reference does.
    """

    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_register_tokens: int | None = None  # None: the aggregator's num_register_tokens
    qkv_bias: bool = True
    proj_bias: bool = True
    ffn_bias: bool = True
    layernorm_eps: float = 1e-6
    init_values: float = 1.0  # LayerScale init
    interpolate_antialias: bool = True
    interpolate_offset: float = 0.0
    embed_dim: int | None = None  # None: the aggregator's embed_dim


@dataclass
class VGGTAggregatorConfig:
    """Sizes of the VGGT Aggregator; the defaults are the released VGGT-1B.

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


# ------------------------------------------------------------------------------------------------
# building blocks
# ------------------------------------------------------------------------------------------------


class LayerScale(nn.Module):
    """Per-channel residual scale ``x * gamma``."""

    def __init__(self, dim: int, init_values: float) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init_values)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class Mlp(nn.Module):
    """``fc2(GELU(fc1(x)))`` with exact (erf) GELU."""

    def __init__(self, dim: int, hidden: int, bias: bool) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden, bias=bias)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim, bias=bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


def rope_positions(grid_h: int, grid_w: int, num_special: int, device: torch.device | None = None):
    """Integer ``(y, x)`` RoPE positions of one frame, ``[num_special + h*w, 2]``.

    Patches get their row-major grid coordinate plus 1; the special tokens sit at ``(0, 0)``.

    Example:
        >>> rope_positions(1, 2, num_special=1).tolist()
        [[0, 0], [1, 1], [1, 2]]
    """
    ys = torch.arange(grid_h, device=device)
    xs = torch.arange(grid_w, device=device)
    grid = torch.stack(torch.meshgrid(ys, xs, indexing="ij"), dim=-1).reshape(-1, 2) + 1
    special = torch.zeros(num_special, 2, dtype=grid.dtype, device=device)
    return torch.cat([special, grid], dim=0)


def rope_tables(positions: torch.Tensor, head_dim: int, base: float, dtype: torch.dtype) -> RopeTables:
    """cos/sin tables ``[N, head_dim]`` for 2-D RoPE: first half rotated by y, second half by x.

    Within a half of size d the angles are ``pos * base**(-2j/d)`` for j < d/2, repeated twice
    (rotate-half layout); they are cast to ``dtype`` before cos/sin.
    """
    half = head_dim // 2
    inv_freq = 1.0 / (base ** (torch.arange(0, half, 2, device=positions.device).float() / half))
    cos, sin = [], []
    for axis in range(2):
        angles = (positions[:, axis].float()[:, None] * inv_freq[None, :]).to(dtype)
        angles = torch.cat([angles, angles], dim=-1)
        cos.append(angles.cos())
        sin.append(angles.sin())
    return torch.cat(cos, dim=-1), torch.cat(sin, dim=-1)


def apply_rope(x: torch.Tensor, tables: RopeTables) -> torch.Tensor:
    """Rotate ``x [..., N, head_dim]``; each half uses rotate-half (channel k pairs with k + d/2)."""
    cos, sin = tables
    half = x.shape[-1] // 2
    quarter = half // 2
    y1, y2, x1, x2 = x.split(quarter, dim=-1)
    rotated = torch.cat([-y2, y1, -x2, x1], dim=-1)
    return x * cos.to(x.dtype) + rotated * sin.to(x.dtype)


class SelfAttention(nn.Module):
    """Multi-head self-attention (SDPA), with optional per-head QK LayerNorm and 2-D RoPE."""

    def __init__(
        self, dim: int, num_heads: int, *, qkv_bias: bool, proj_bias: bool, qk_norm: bool, eps: float
    ) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.qkv = nn.Linear(dim, 3 * dim, bias=qkv_bias)
        self.q_norm = nn.LayerNorm(self.head_dim, eps=eps) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(self.head_dim, eps=eps) if qk_norm else nn.Identity()
        self.proj = nn.Linear(dim, dim, bias=proj_bias)

    def forward(self, x: torch.Tensor, rope: RopeTables | None = None) -> torch.Tensor:
        b, n, c = x.shape
        qkv = self.qkv(x).reshape(b, n, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)
        q, k = self.q_norm(q), self.k_norm(k)
        if rope is not None:
            q, k = apply_rope(q, rope), apply_rope(k, rope)
        out = F.scaled_dot_product_attention(q.to(v.dtype), k.to(v.dtype), v)
        return self.proj(out.transpose(1, 2).reshape(b, n, c))


class Block(nn.Module):
    """Pre-norm transformer block: ``x += ls1(attn(norm1(x)))``, ``x += ls2(mlp(norm2(x)))``."""

    def __init__(
        self,
        dim: int,
        num_heads: int,
        *,
        mlp_ratio: float,
        qkv_bias: bool,
        proj_bias: bool,
        ffn_bias: bool,
        qk_norm: bool,
        eps: float,
        init_values: float,
    ) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=eps)
        self.attn = SelfAttention(
            dim, num_heads, qkv_bias=qkv_bias, proj_bias=proj_bias, qk_norm=qk_norm, eps=eps
        )
        self.ls1 = LayerScale(dim, init_values)
        self.norm2 = nn.LayerNorm(dim, eps=eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio), bias=ffn_bias)
        self.ls2 = LayerScale(dim, init_values)

    def forward(self, x: torch.Tensor, rope: RopeTables | None = None) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x), rope))
        return x + self.ls2(self.mlp(self.norm2(x)))


class _PatchConv(nn.Module):
    """14x14 stride-14 conv, flattened to tokens ``[N, h*w, C]`` (key ``patch_embed.proj``)."""

    def __init__(self, patch_size: int, dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


class DinoV2PatchEmbed(nn.Module):
    """DINOv2 ViT with registers; returns the normalised patch tokens (``x_norm_patchtokens``)."""

    def __init__(
        self, cfg: DinoV2Config, *, img_size: int, patch_size: int, dim: int, num_register_tokens: int
    ) -> None:
        super().__init__()
        self.cfg = cfg
        self.patch_size = patch_size
        self.num_register_tokens = num_register_tokens
        grid = img_size // patch_size
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + grid * grid, dim))
        self.register_tokens = nn.Parameter(torch.zeros(1, num_register_tokens, dim))
        self.mask_token = nn.Parameter(torch.zeros(1, dim), requires_grad=False)  # unused at inference
        self.patch_embed = _PatchConv(patch_size, dim)
        self.blocks = nn.ModuleList(
            Block(
                dim,
                cfg.num_heads,
                mlp_ratio=cfg.mlp_ratio,
                qkv_bias=cfg.qkv_bias,
                proj_bias=cfg.proj_bias,
                ffn_bias=cfg.ffn_bias,
                qk_norm=False,
                eps=cfg.layernorm_eps,
                init_values=cfg.init_values,
            )
            for _ in range(cfg.depth)
        )
        self.norm = nn.LayerNorm(dim, eps=cfg.layernorm_eps)

    def resized_pos_embed(self, grid_h: int, grid_w: int) -> torch.Tensor:
        """Position embedding ``[1, 1 + h*w, C]`` (cls first) for a ``grid_h x grid_w`` patch grid.

        The patch part is resized bicubically (antialias on) in float32; the cls entry is kept.
        """
        pos = self.pos_embed
        m = math.isqrt(pos.shape[1] - 1)
        if grid_h == m and grid_w == m:
            return pos
        with _no_autocast(pos.device):
            pos = pos.float()
            grid = pos[:, 1:].reshape(1, m, m, -1).permute(0, 3, 1, 2)
            offset = self.cfg.interpolate_offset
            if offset:
                size_kw: dict[str, Any] = {"scale_factor": ((grid_h + offset) / m, (grid_w + offset) / m)}
            else:
                size_kw = {"size": (grid_h, grid_w)}
            grid = F.interpolate(grid, mode="bicubic", antialias=self.cfg.interpolate_antialias, **size_kw)
            grid = grid.permute(0, 2, 3, 1).reshape(1, grid_h * grid_w, -1)
            return torch.cat([pos[:, :1], grid], dim=1)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """``images [N, 3, H, W]`` (already normalised) -> patch tokens ``[N, h*w, C]``."""
        n, _, h, w = images.shape
        x = self.patch_embed(images)
        x = torch.cat([self.cls_token.expand(n, -1, -1).to(x.dtype), x], dim=1)
        x = x + self.resized_pos_embed(h // self.patch_size, w // self.patch_size).to(x.dtype)
        registers = self.register_tokens.expand(n, -1, -1).to(x.dtype)
        x = torch.cat([x[:, :1], registers, x[:, 1:]], dim=1)
        for blk in self.blocks:
            x = blk(x)
        return self.norm(x[:, 1 + self.num_register_tokens :])


@contextlib.contextmanager
def _no_autocast(device: torch.device) -> Iterator[None]:
    if device.type in ("cpu", "cuda"):
        with torch.autocast(device_type=device.type, enabled=False):
            yield
    else:
        yield


def _autocast(device: torch.device, dtype: torch.dtype | None) -> contextlib.AbstractContextManager:
    if dtype is None or dtype == torch.float32:
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, dtype=dtype)


def _first_frame_expand(token: torch.Tensor, batch: int, frames: int) -> torch.Tensor:
    """``token [1, 2, n, C]`` -> ``[B*S, n, C]``: variant 0 for frame 0, variant 1 for the others."""
    first = token[:, :1].expand(batch, 1, *token.shape[2:])
    rest = token[:, 1:].expand(batch, frames - 1, *token.shape[2:])
    return torch.cat([first, rest], dim=1).reshape(batch * frames, *token.shape[2:])


# ------------------------------------------------------------------------------------------------
# the aggregator
# ------------------------------------------------------------------------------------------------


class VGGTAggregator(nn.Module):
    """The VGGT Aggregator, state-dict compatible with the ``aggregator.*`` weights of VGGT-1B.

    Frozen and in eval mode by default: ``train()`` keeps a frozen aggregator in eval mode (call
    :meth:`unfreeze` first to fine-tune it).

    Example:
        >>> import torch
        >>> with torch.device("meta"):
        ...     big = VGGTAggregator()  # VGGT-1B shapes, no memory
        >>> sum(p.numel() for p in big.parameters())
        909112320
    """

    def __init__(
        self,
        config: VGGTAggregatorConfig | None = None,
        *,
        frozen: bool = True,
        grad_checkpointing: bool = False,
    ) -> None:
        super().__init__()
        cfg = config if config is not None else VGGTAggregatorConfig()
        self.config = cfg
        self.grad_checkpointing = grad_checkpointing
        dim = cfg.embed_dim
        self.camera_token = nn.Parameter(torch.zeros(1, 2, 1, dim))
        self.register_token = nn.Parameter(torch.zeros(1, 2, cfg.num_register_tokens, dim))
        self.patch_embed = DinoV2PatchEmbed(
            cfg.patch_embed,
            img_size=cfg.img_size,
            patch_size=cfg.patch_size,
            dim=dim,
            num_register_tokens=cfg.dino_register_tokens,
        )
        self.frame_blocks = nn.ModuleList(self._make_block() for _ in range(cfg.depth))
        self.global_blocks = nn.ModuleList(self._make_block() for _ in range(cfg.depth))
        self._set_norm_buffers()
        self.reset_parameters()
        self.frozen = False
        if frozen:
            self.freeze()

    def _make_block(self) -> Block:
        cfg = self.config
        return Block(
            cfg.embed_dim,
            cfg.num_heads,
            mlp_ratio=cfg.mlp_ratio,
            qkv_bias=cfg.qkv_bias,
            proj_bias=cfg.proj_bias,
            ffn_bias=cfg.ffn_bias,
            qk_norm=cfg.qk_norm,
            eps=cfg.layernorm_eps,
            init_values=cfg.init_values,
        )

    def _set_norm_buffers(self, device: torch.device | None = None) -> None:
        """(Re)create the ImageNet mean/std buffers in float32 (non-persistent: not in state_dict)."""
        for name, values in (("_resnet_mean", IMAGENET_MEAN), ("_resnet_std", IMAGENET_STD)):
            tensor = torch.tensor(values, dtype=torch.float32, device=device).view(1, 1, 3, 1, 1)
            self.register_buffer(name, tensor, persistent=False)

    @torch.no_grad()
    def reset_parameters(self) -> None:
        """Random init (truncated-normal linears, small special tokens); pretrained weights replace it."""
        for module in self.modules():
            if isinstance(module, nn.Linear):
                nn.init.trunc_normal_(module.weight, std=0.02)
                if module.bias is not None:
                    nn.init.zeros_(module.bias)
        pe = self.patch_embed
        nn.init.trunc_normal_(pe.pos_embed, std=0.02)
        for token in (pe.cls_token, pe.register_tokens, self.camera_token, self.register_token):
            nn.init.normal_(token, std=1e-6)
        nn.init.zeros_(pe.mask_token)

    # --- freezing ---------------------------------------------------------------------------------

    def freeze(self) -> VGGTAggregator:
        """No gradients, eval mode, and ``train()`` keeps it in eval."""
        self.frozen = True
        self.requires_grad_(False)
        return super().train(False)

    def unfreeze(self) -> VGGTAggregator:
        """Make parameters trainable again (``mask_token`` stays frozen, as in the reference)."""
        self.frozen = False
        self.requires_grad_(True)
        self.patch_embed.mask_token.requires_grad_(False)
        return self

    def train(self, mode: bool = True) -> VGGTAggregator:
        return super().train(mode and not self.frozen)

    # --- properties ------------------------------------------------------------------------------

    @property
    def patch_start_idx(self) -> int:
        return self.config.patch_start_idx

    @property
    def out_dim(self) -> int:
        """Channels of one output layer (2C: frame half then global half)."""
        return 2 * self.config.embed_dim

    def resolve_layers(self, layers: Sequence[int] | int | None = None) -> tuple[int, ...]:
        """Sorted unique layer indices to return.

        ``None`` uses ``config.default_layers`` (4, 11, 17, 23) clipped to ``depth - 1``; explicit
        indices must lie in ``[-depth, depth)`` (negative counts from the end).

        Example:
            >>> VGGTAggregator(VGGTAggregatorConfig.tiny(depth=12)).resolve_layers()
            (4, 11)
        """
        depth = self.config.depth
        if layers is None:
            return tuple(sorted({min(i, depth - 1) for i in self.config.default_layers}))
        if isinstance(layers, int):
            layers = (layers,)
        bad = [i for i in layers if not -depth <= int(i) < depth]
        if bad or len(layers) == 0:
            raise ValueError(f"VGGTAggregator: layers {list(layers)} must be in [-{depth}, {depth})")
        return tuple(sorted({int(i) % depth for i in layers}))

    # --- forward ---------------------------------------------------------------------------------

    def forward(
        self,
        images: torch.Tensor,
        layers: Sequence[int] | int | None = None,
        *,
        autocast_dtype: torch.dtype | None = None,
    ) -> tuple[dict[int, torch.Tensor], int]:
        """``images [B, S, 3, H, W]`` in [0, 1] -> ``({layer: [B, S, P, 2C]}, patch_start_idx)``.

        Only ``layers`` are kept (see :meth:`resolve_layers`) and no block after the last of them
        runs. ``autocast_dtype=torch.bfloat16`` runs under autocast (the position-embedding resize
        stays float32).
        """
        self._check_images(images)
        wanted = self.resolve_layers(layers)
        b, s = images.shape[:2]
        with _autocast(images.device, autocast_dtype):
            tokens = self.embed_tokens(images)
            rope = self._rope(images.shape[-2:], tokens.dtype, tokens.device)
            outputs = self._run_blocks(tokens, rope, b, s, wanted)
        return outputs, self.patch_start_idx

    def _check_images(self, images: torch.Tensor) -> None:
        p = self.config.patch_size
        if images.ndim != 5 or images.shape[2] != 3:
            raise StemVLAInputError(
                f"VGGTAggregator: images expected shape [B, S, 3, H, W], got {list(images.shape)}"
            )
        if images.shape[-1] % p or images.shape[-2] % p:
            raise StemVLAInputError(
                f"VGGTAggregator: images H and W must be multiples of {p}, got {list(images.shape)}"
            )
        check_value(images, "images", floating=True, module="VGGTAggregator")

    def normalize(self, images: torch.Tensor) -> torch.Tensor:
        """ImageNet-normalise ``[B, S, 3, H, W]`` in [0, 1] and flatten frames to ``[B*S, 3, H, W]``."""
        work = torch.promote_types(images.dtype, torch.float32)
        x = (images.to(work) - self._resnet_mean.to(work)) / self._resnet_std.to(work)
        weight = self.patch_embed.patch_embed.proj.weight
        return x.flatten(0, 1).to(weight.dtype)

    def embed_tokens(self, images: torch.Tensor) -> torch.Tensor:
        """The sequence entering the first block: ``[B*S, P, C]`` = camera | registers | patches."""
        b, s = images.shape[:2]
        patches = self.patch_embed(self.normalize(images))
        camera = _first_frame_expand(self.camera_token, b, s).to(patches.dtype)
        registers = _first_frame_expand(self.register_token, b, s).to(patches.dtype)
        return torch.cat([camera, registers, patches], dim=1)

    def _rope(self, hw: Sequence[int], dtype: torch.dtype, device: torch.device) -> RopeTables:
        p = self.config.patch_size
        pos = rope_positions(hw[0] // p, hw[1] // p, self.patch_start_idx, device=device)
        return rope_tables(pos, self.config.head_dim, self.config.rope_freq, dtype)

    def _call_block(self, block: Block, x: torch.Tensor, rope: RopeTables) -> torch.Tensor:
        if self.grad_checkpointing and self.training and torch.is_grad_enabled():
            return checkpoint(block, x, rope, use_reentrant=False)
        return block(x, rope)

    def _run_blocks(
        self, tokens: torch.Tensor, rope: RopeTables, b: int, s: int, wanted: tuple[int, ...]
    ) -> dict[int, torch.Tensor]:
        """Alternate frame/global blocks up to the last wanted layer, keeping only wanted outputs."""
        cfg = self.config
        p, c = tokens.shape[-2:]
        global_rope = (rope[0].repeat(s, 1), rope[1].repeat(s, 1))
        last, size = wanted[-1], cfg.aa_block_size
        outputs: dict[int, torch.Tensor] = {}
        for group in range(last // size + 1):
            halves: dict[str, dict[int, torch.Tensor]] = {"frame": {}, "global": {}}
            for kind in cfg.aa_order:
                for i in range(group * size, (group + 1) * size):
                    if kind == cfg.aa_order[-1] and i > last:
                        break
                    if kind == "frame":
                        x = self._call_block(self.frame_blocks[i], tokens.reshape(b * s, p, c), rope)
                    else:
                        x = self._call_block(self.global_blocks[i], tokens.reshape(b, s * p, c), global_rope)
                    tokens = x
                    if i in wanted:
                        halves[kind][i] = x.reshape(b, s, p, c)
            for i, frame_half in halves["frame"].items():
                outputs[i] = torch.cat([frame_half, halves["global"].pop(i)], dim=-1)
        return outputs

    # --- checkpoints -----------------------------------------------------------------------------

    @classmethod
    def from_pretrained(
        cls,
        path_or_repo_id: str | Path = DEFAULT_HUB_ID,
        config: VGGTAggregatorConfig | None = None,
        *,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str = "cpu",
        prefix: str | None = None,
        frozen: bool = True,
    ) -> VGGTAggregator:
        """Load aggregator weights strictly from a VGGT checkpoint.

        ``path_or_repo_id``: a ``model.pt`` (full VGGT state dict), a ``.safetensors`` file, a
        directory holding one of them, or a Hugging Face hub id (``model.pt`` is downloaded).
        ``prefix``: the key prefix to strip; ``None`` strips ``aggregator.`` when present. Keys
        outside the prefix (the camera/depth/point/track heads) are ignored.

        Example:
            >>> agg = VGGTAggregator.from_pretrained("/path/to/VGGT-1B/model.pt")  # doctest: +SKIP
        """
        cfg = config if config is not None else VGGTAggregatorConfig()
        file = resolve_checkpoint(path_or_repo_id)
        state = load_aggregator_state(file, prefix)
        with torch.device("meta"):
            model = cls(cfg, frozen=False)
        _check_state_dict(model, state, file)
        state = {k: v.to(dtype) if v.is_floating_point() else v for k, v in state.items()}
        model.load_state_dict(state, strict=True, assign=True)
        model._set_norm_buffers(device=torch.device("cpu"))
        model = model.to(device)
        return model.freeze() if frozen else model.unfreeze()


def resolve_checkpoint(path_or_repo_id: str | Path) -> Path:
    """A local checkpoint file for a file path, a directory, or a hub id (downloads ``model.pt``)."""
    path = Path(path_or_repo_id).expanduser()
    if path.is_file():
        return path
    if path.is_dir():
        for name in ("model.safetensors", "model.pt"):
            if (path / name).is_file():
                return path / name
        found = sorted(path.glob("*.safetensors")) + sorted(path.glob("*.pt")) + sorted(path.glob("*.pth"))
        if len(found) == 1:
            return found[0]
        raise VGGTCheckpointError(
            f"directory {path} must hold model.safetensors, model.pt or exactly one *.safetensors/*.pt "
            f"file; found {[f.name for f in found]}"
        )
    text = str(path_or_repo_id)
    if _looks_like_path(text):
        raise VGGTCheckpointError(f"VGGT checkpoint {text!r} does not exist")
    return _download_from_hub(text)


def _looks_like_path(text: str) -> bool:
    return (
        text.startswith(("/", ".", "~"))
        or text.endswith((".pt", ".pth", ".safetensors", ".bin"))
        or text.count("/") != 1
    )


def _download_from_hub(repo_id: str) -> Path:
    """``hf_hub_download(repo_id, "model.pt")`` with an error that says what to do offline."""
    try:
        import huggingface_hub

        return Path(huggingface_hub.hf_hub_download(repo_id, "model.pt"))
    except Exception as err:  # offline, gated, missing repo: all end the same way for the caller
        raise VGGTCheckpointError(
            f"could not get model.pt of the Hugging Face hub repo {repo_id!r} "
            f"({type(err).__name__}: {err}). Without network access, download it elsewhere "
            f"(e.g. `huggingface-cli download {repo_id} model.pt`) and pass the local file or "
            f"directory to VGGTAggregator.from_pretrained."
        ) from err


def load_aggregator_state(file: Path, prefix: str | None = None) -> dict[str, torch.Tensor]:
    """The aggregator entries of a checkpoint file, prefix stripped, head keys dropped.

    Safetensors files are read key by key (only the aggregator tensors are loaded); ``torch.save``
    files are loaded weights-only and memory-mapped.
    """
    if file.suffix == ".safetensors":
        from safetensors import safe_open

        try:
            with safe_open(str(file), framework="pt", device="cpu") as f:
                mapping = _aggregator_key_map(list(f.keys()), prefix, file)
                return {new: f.get_tensor(old) for new, old in mapping.items()}
        except VGGTCheckpointError:
            raise
        except Exception as err:
            raise VGGTCheckpointError(f"cannot read VGGT checkpoint {file}: {err}") from err
    state = _read_torch_state_dict(file)
    mapping = _aggregator_key_map(list(state), prefix, file)
    return {new: state[old] for new, old in mapping.items()}


def _read_torch_state_dict(file: Path) -> Mapping[str, torch.Tensor]:
    """A weights-only, memory-mapped ``torch.load``, unwrapping ``{"state_dict": ...}``/``{"model": ...}``."""
    try:
        obj = torch.load(file, weights_only=True, map_location="cpu", mmap=True)
    except Exception as err:
        raise VGGTCheckpointError(f"cannot read VGGT checkpoint {file}: {err}") from err
    for wrapper in ("state_dict", "model"):
        if isinstance(obj, Mapping) and set(obj) == {wrapper} and isinstance(obj[wrapper], Mapping):
            obj = obj[wrapper]
    if not isinstance(obj, Mapping):
        raise VGGTCheckpointError(f"{file} does not hold a state dict (got {type(obj).__name__})")
    return obj


def _aggregator_key_map(names: Sequence[str], prefix: str | None, file: Path) -> dict[str, str]:
    """Model key -> checkpoint key: strip ``prefix`` (auto: ``aggregator.`` when present), drop the rest."""
    if prefix is None:
        prefix = "aggregator." if any(k.startswith("aggregator.") for k in names) else ""
    mapping = {k[len(prefix) :]: k for k in names if k.startswith(prefix) and not k.startswith(HEAD_PREFIXES)}
    if not mapping:
        raise VGGTCheckpointError(f"{file}: no key starts with prefix {prefix!r}")
    return mapping


def _key_list(names: Sequence[str], limit: int = 12) -> str:
    names = sorted(names)
    extra = f" ... and {len(names) - limit} more" if len(names) > limit else ""
    return f"{len(names)} [{', '.join(names[:limit])}{extra}]"


def _check_state_dict(model: nn.Module, state: Mapping[str, torch.Tensor], file: Path) -> None:
    """Raise one error naming missing, unexpected and mis-shaped keys (strict-load contract)."""
    expected = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    shapes = [
        f"{k}: checkpoint {list(state[k].shape)} vs model {list(shape)}"
        for k, shape in expected.items()
        if k in state and tuple(state[k].shape) != shape
    ]
    if missing or unexpected or shapes:
        parts = [f"{file} does not match VGGTAggregator({model.config})"]
        if missing:
            parts.append(f"missing keys: {_key_list(missing)}")
        if unexpected:
            parts.append(f"unexpected keys: {_key_list(unexpected)}")
        if shapes:
            parts.append(f"shape mismatches: {_key_list(shapes)}")
        raise VGGTCheckpointError("; ".join(parts))


# ------------------------------------------------------------------------------------------------
# per-frame features
# ------------------------------------------------------------------------------------------------

_REDUCE_MODES = ("concat", "mean", "last")


class VGGTFeatureEncoder(nn.Module):
    """Per-frame VGGT patch features: ``frames [..., 3, H, W]`` -> ``[..., num_tokens, out_dim]``.

    Each frame is its own one-frame scene (S = 1), so features are cacheable per frame. Frames are
    uint8 (0-255) or float in [0, 1], resized (bilinear, antialias) to ``image_size``; the special
    tokens are dropped; the requested layers are combined by ``reduce`` (``"concat"`` on channels,
    ``"mean"``, or ``"last"``); ``pool`` average-pools the patch grid by an integer factor.

    Example:
        >>> import torch
        >>> enc = VGGTFeatureEncoder(VGGTAggregator(VGGTAggregatorConfig.tiny()), image_size=56, pool=2)
        >>> enc(torch.zeros(4, 3, 128, 128, dtype=torch.uint8)).shape
        torch.Size([4, 4, 64])
    """

    def __init__(
        self,
        aggregator: VGGTAggregator,
        *,
        image_size: int | tuple[int, int] = 224,
        layers: Sequence[int] | int | None = None,
        reduce: str = "concat",
        pool: int = 1,
        autocast_dtype: torch.dtype | None = None,
        chunk_size: int | None = None,
    ) -> None:
        super().__init__()
        if reduce not in _REDUCE_MODES:
            raise ValueError(f"VGGTFeatureEncoder: reduce must be one of {_REDUCE_MODES}, got {reduce!r}")
        self.aggregator = aggregator
        self.image_size = _pair(image_size)
        self.layers = aggregator.resolve_layers(layers)
        self.reduce = reduce
        self.pool = int(pool)
        self.autocast_dtype = autocast_dtype
        self.chunk_size = chunk_size
        self._check_geometry()

    def _check_geometry(self) -> None:
        p = self.aggregator.config.patch_size
        if any(s % p or s <= 0 for s in self.image_size):
            raise ValueError(f"VGGTFeatureEncoder: image_size {self.image_size} must be multiples of {p}")
        if self.pool < 1 or any((s // p) % self.pool for s in self.image_size):
            raise ValueError(
                f"VGGTFeatureEncoder: pool {self.pool} must divide the patch grid "
                f"{tuple(s // p for s in self.image_size)}"
            )

    @property
    def grid_size(self) -> tuple[int, int]:
        """Patch grid after pooling."""
        p = self.aggregator.config.patch_size
        return self.image_size[0] // p // self.pool, self.image_size[1] // p // self.pool

    @property
    def num_tokens(self) -> int:
        return self.grid_size[0] * self.grid_size[1]

    @property
    def out_dim(self) -> int:
        per_layer = self.aggregator.out_dim
        return per_layer * len(self.layers) if self.reduce == "concat" else per_layer

    def train(self, mode: bool = True) -> VGGTFeatureEncoder:
        """Stays in eval mode while the aggregator is frozen."""
        return super().train(mode and not self.aggregator.frozen)

    def describe(self) -> dict[str, Any]:
        """JSON-able settings that determine the features (for feature-cache keys; add a weights id)."""
        return {
            "aggregator": asdict(self.aggregator.config),
            "image_size": list(self.image_size),
            "layers": list(self.layers),
            "reduce": self.reduce,
            "pool": self.pool,
            "autocast_dtype": None if self.autocast_dtype is None else str(self.autocast_dtype),
        }

    @property
    def _run_layers(self) -> tuple[int, ...]:
        return self.layers[-1:] if self.reduce == "last" else self.layers

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        check_frames(frames, "frames", module=type(self).__name__)
        lead = frames.shape[:-3]
        flat = frames.reshape(-1, *frames.shape[-3:])
        if flat.shape[0] == 0:
            return torch.zeros(*lead, self.num_tokens, self.out_dim, device=frames.device)
        chunk = self.chunk_size or flat.shape[0]
        feats = torch.cat([self._encode(part) for part in flat.split(chunk)], dim=0)
        return feats.reshape(*lead, self.num_tokens, self.out_dim).to(frames.device)

    def _prepare(self, frames: torch.Tensor) -> torch.Tensor:
        """uint8 or [0, 1] float ``[N, 3, H, W]`` -> float32 in [0, 1] at ``image_size``."""
        device = self.aggregator.camera_token.device
        x = frames.to(device)
        x = x.float() / 255.0 if x.dtype == torch.uint8 else x.float()
        if tuple(x.shape[-2:]) != self.image_size:
            x = F.interpolate(x, size=self.image_size, mode="bilinear", align_corners=False, antialias=True)
        return x

    def _encode(self, frames: torch.Tensor) -> torch.Tensor:
        images = self._prepare(frames)[:, None]
        outs, start = self.aggregator(images, self._run_layers, autocast_dtype=self.autocast_dtype)
        feats = [self._pool(outs[i][:, 0, start:]) for i in self._run_layers]
        if self.reduce == "concat":
            return torch.cat(feats, dim=-1)
        if self.reduce == "mean":
            return torch.stack(feats, dim=0).mean(dim=0)
        return feats[-1]

    def _pool(self, tokens: torch.Tensor) -> torch.Tensor:
        """Average-pool patch tokens ``[N, h*w, D]`` on their grid by ``pool``."""
        if self.pool == 1:
            return tokens
        p = self.aggregator.config.patch_size
        h, w = self.image_size[0] // p, self.image_size[1] // p
        grid = tokens.transpose(1, 2).reshape(tokens.shape[0], -1, h, w)
        grid = F.avg_pool2d(grid, kernel_size=self.pool)
        return grid.flatten(2).transpose(1, 2)


def _pair(size: int | Sequence[int]) -> tuple[int, int]:
    if isinstance(size, int):
        return size, size
    h, w = size
    return int(h), int(w)


def check_frames(frames: torch.Tensor, key: NestedKey, *, module: str) -> torch.Tensor:
    """Frames must be ``[..., 3, H, W]``, uint8 or float in [0, 1], finite."""
    check_value(frames, key, trailing_shape=(3, None, None), dtype=_FRAME_DTYPES, module=module)
    if frames.is_floating_point() and frames.numel() and (frames.min() < 0 or frames.max() > 1):
        raise StemVLAInputError(
            f"{module}: input {key!r} is float with values in [{float(frames.min()):.3g}, "
            f"{float(frames.max()):.3g}]; expected [0, 1] (pass uint8 for 0-255 images)"
        )
    return frames


class VGGTFeatures(TensorDictModuleBase):
    """TensorDict wrapper of :class:`VGGTFeatureEncoder`: ``in_key`` frames -> ``out_key`` features.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from stemvla import keys
        >>> enc = VGGTFeatureEncoder(VGGTAggregator(VGGTAggregatorConfig.tiny()), image_size=28)
        >>> td = TensorDict({keys.HISTORY_IMAGE: torch.zeros(2, 3, 3, 64, 64, dtype=torch.uint8)}, [2])
        >>> VGGTFeatures(enc)(td)[keys.HISTORY_GEOMETRY].shape
        torch.Size([2, 3, 4, 64])
    """

    def __init__(
        self,
        encoder: VGGTFeatureEncoder,
        in_key: NestedKey = keys.HISTORY_IMAGE,
        out_key: NestedKey = keys.HISTORY_GEOMETRY,
    ) -> None:
        super().__init__()
        self.encoder = encoder
        self.in_keys = [in_key]
        self.out_keys = [out_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        name = type(self).__name__
        key = self.in_keys[0]
        frames = check_tensor(
            tensordict, key, trailing_shape=(3, None, None), dtype=_FRAME_DTYPES, module=name
        )
        check_frames(frames, key, module=name)
        tensordict.set(self.out_keys[0], self.encoder(frames))
        return tensordict
