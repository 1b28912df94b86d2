"""Training-only foresight heads: FSGWP (future VGGT features) and the future-pixel head.

Both decode the 9 ``<spatial-geometric>`` latents MAE-style: a grid of learned mask tokens (one per
output position) is appended to the latents, a few transformer layers mix them, and a linear layer
reads each mask token out. The inference policy never runs these heads.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from stemvla.modules.heads import FutureGeometryHead, ForesightDecoderConfig
    >>> head = FutureGeometryHead(ForesightDecoderConfig(hidden_size=32, width=32, depth=1, num_heads=2),
    ...                           num_tokens=16, feature_dim=24)
    >>> td = TensorDict({("latent", "geometry"): torch.randn(2, 9, 32)}, batch_size=[2])
    >>> head(td)["prediction", "future_geometry"].shape
    torch.Size([2, 16, 24])
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from stemvla import keys
from stemvla._checks import check_tensor


@dataclass
class ForesightDecoderConfig:
    """Sizes of an MAE-style foresight decoder.

    Attributes:
        hidden_size: width of the backbone latents it reads.
        width: token width inside the decoder.
        depth: number of decoder transformer layers.
        num_heads: attention heads per decoder layer (must divide ``width``).
        mlp_ratio: hidden width of each layer's MLP as a multiple of ``width``.
    """

    hidden_size: int = 384
    width: int = 384
    depth: int = 2
    num_heads: int = 8
    mlp_ratio: float = 4.0


class ForesightDecoder(nn.Module):
    """Latents ``[B, Q, hidden]`` -> ``[B, num_outputs, out_dim]`` through learned mask tokens."""

    def __init__(self, config: ForesightDecoderConfig, num_outputs: int, out_dim: int) -> None:
        super().__init__()
        w = config.width
        self.num_outputs = num_outputs
        self.in_proj = nn.Linear(config.hidden_size, w)
        self.mask_token = nn.Parameter(torch.zeros(1, 1, w))
        self.pos_embed = nn.Parameter(torch.randn(1, num_outputs, w) * 0.02)
        layer = nn.TransformerEncoderLayer(
            w,
            config.num_heads,
            int(w * config.mlp_ratio),
            dropout=0.0,
            activation="gelu",
            batch_first=True,
            norm_first=True,
        )
        self.blocks = nn.TransformerEncoder(layer, config.depth, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(w)
        self.out = nn.Linear(w, out_dim)

    def forward(self, latents: torch.Tensor) -> torch.Tensor:
        b = latents.shape[0]
        queries = self.mask_token.expand(b, self.num_outputs, -1) + self.pos_embed
        x = torch.cat([self.in_proj(latents), queries], dim=1)
        x = self.blocks(x)
        return self.out(self.norm(x[:, -self.num_outputs :]))


class _HeadBase(TensorDictModuleBase):
    def __init__(self, in_key: NestedKey, out_key: NestedKey, hidden: int) -> None:
        super().__init__()
        self.in_keys = [in_key]
        self.out_keys = [out_key]
        self._hidden = hidden

    def _latents(self, td: TensorDictBase) -> torch.Tensor:
        lat = check_tensor(
            td,
            self.in_keys[0],
            trailing_shape=(None, self._hidden),
            floating=True,
            module=type(self).__name__,
        )
        return lat.reshape(-1, *lat.shape[-2:])


class FutureGeometryHead(_HeadBase):
    """FSGWP: predicts the VGGT features ``[P, Cg]`` of frame t+n from ``("latent","geometry")``."""

    def __init__(
        self,
        config: ForesightDecoderConfig,
        num_tokens: int,
        feature_dim: int,
        *,
        in_key: NestedKey = keys.LATENT_GEOMETRY,
        out_key: NestedKey = keys.PRED_FUTURE_GEOMETRY,
    ) -> None:
        super().__init__(in_key, out_key, config.hidden_size)
        self.num_tokens = num_tokens
        self.feature_dim = feature_dim
        self.decoder = ForesightDecoder(config, num_tokens, feature_dim)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        pred = self.decoder(self._latents(td))
        td.set(self.out_keys[0], pred.reshape(*td.batch_size, self.num_tokens, self.feature_dim))
        return td


class FutureImageHead(_HeadBase):
    """Predicts the pixels of frame t+n, ``[3, S, S]`` in [0, 1] units, from ``("latent","geometry")``."""

    def __init__(
        self,
        config: ForesightDecoderConfig,
        image_size: int = 64,
        patch_size: int = 8,
        *,
        in_key: NestedKey = keys.LATENT_GEOMETRY,
        out_key: NestedKey = keys.PRED_FUTURE_IMAGE,
    ) -> None:
        super().__init__(in_key, out_key, config.hidden_size)
        if image_size % patch_size:
            raise ValueError(
                f"FutureImageHead: image_size={image_size} is not a multiple of patch_size={patch_size}"
            )
        self.image_size = image_size
        self.patch_size = patch_size
        self.grid = image_size // patch_size
        self.decoder = ForesightDecoder(config, self.grid**2, 3 * patch_size**2)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        patches = self.decoder(self._latents(td))  # [B, g*g, 3*p*p]
        b, g, p = patches.shape[0], self.grid, self.patch_size
        img = patches.reshape(b, g, g, 3, p, p).permute(0, 3, 1, 4, 2, 5).reshape(b, 3, g * p, g * p)
        td.set(self.out_keys[0], img.reshape(*td.batch_size, 3, self.image_size, self.image_size))
        return td


def image_target(frames: torch.Tensor, size: int) -> torch.Tensor:
    """uint8 or [0,1] float frames ``[..., 3, H, W]`` -> float ``[..., 3, size, size]`` in [0, 1]."""
    x = frames.float() / 255.0 if frames.dtype == torch.uint8 else frames.float()
    lead = x.shape[:-3]
    x = x.reshape(-1, *x.shape[-3:])
    if x.shape[-1] != size or x.shape[-2] != size:
        x = F.interpolate(x, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
    return x.reshape(*lead, 3, size, size)


def grid_side(num_tokens: int) -> int:
    """Side of a square patch grid with ``num_tokens`` cells (raises if not square)."""
    side = math.isqrt(num_tokens)
    if side * side != num_tokens:
        raise ValueError(f"expected a square number of patch tokens, got {num_tokens}")
    return side
