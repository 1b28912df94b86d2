"""Image encoder: MAE ViT (``transformers.ViTMAEModel``, no masking) + Perceiver resampler + Linear to D.

Per camera (agentview ``IMAGE`` and, optionally, ``WRIST_IMAGE``), as in Seer: the uint8 image is
resized to the ViT's input size and normalised with its mean/std, the ViT yields a CLS token and
patch tokens (in raster order: masking is disabled *and* the patch shuffle is fixed to the
identity), a shared resampler turns the patch tokens into ``num_latents`` tokens, and per-camera
Linear layers map them (and, optionally, the CLS token) to the backbone width ``D``. Cameras are
concatenated: per camera ``[latents (num_latents), cls (1, optional)]``.

The ViT is either random-init from the config sizes (tiny/small presets, trainable by default) or
loaded with ``ViTMAEModel.from_pretrained(pretrained)`` from a hub id (e.g.
``"facebook/vit-mae-base"``), the HF cache or a local directory (frozen by default). A frozen ViT
has ``requires_grad=False``, stays in eval mode when the parent calls ``.train()`` and runs under
``torch.no_grad()``.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from stemvla import keys
    >>> from stemvla.modules.image_encoder import ImageEncoder, ImageEncoderConfig
    >>> cfg = ImageEncoderConfig(out_dim=32, image_size=32, patch_size=8, hidden_size=32, num_layers=1,
    ...                          num_heads=2, intermediate_size=64, num_latents=4, resampler_depth=1,
    ...                          resampler_heads=2, resampler_dim_head=16)
    >>> enc = ImageEncoder.from_config(cfg)
    >>> td = TensorDict({keys.IMAGE: torch.zeros(2, 3, 64, 64, dtype=torch.uint8),
    ...                  keys.WRIST_IMAGE: torch.zeros(2, 3, 64, 64, dtype=torch.uint8)}, [2])
    >>> enc(td)[keys.TOKENS_IMAGE].shape
    torch.Size([2, 10, 32])
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from transformers import ViTMAEConfig, ViTMAEModel

from stemvla import keys
from stemvla._checks import NestedKey, StemVLAInputError, check_tensor
from stemvla.modules.attention import HF_ATTENTION
from stemvla.modules.resampler import PerceiverResamplerConfig, PerceiverResamplerNet

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass
class ImageEncoderConfig:
    """Sizes of an :class:`ImageEncoder`.

    Attributes:
        out_dim: output token width ``D`` (the backbone hidden size).
        pretrained: hub id or local directory for ``ViTMAEModel.from_pretrained``; ``None`` builds a
            random-init ViT from the sizes below (which are ignored when loading).
        trainable: train the ViT; ``None`` means trainable iff ``pretrained`` is ``None``.
        image_size: side of the square ViT input; camera images are resized to it (bilinear).
        patch_size: side of a square ViT patch in pixels.
        hidden_size: ViT token width, also the resampler's width.
        num_layers: number of ViT transformer layers.
        num_heads: attention heads per ViT layer.
        intermediate_size: hidden width of each ViT layer's MLP.
        num_latents: resampler tokens per camera.
        resampler_depth: number of (cross-attention, feed-forward) layers of the resampler.
        resampler_heads: attention heads of the resampler.
        resampler_dim_head: width of one resampler attention head.
        use_wrist: also encode ``WRIST_IMAGE``.
        use_cls: add the ViT CLS token as one extra token per camera (Seer style).
        image_mean: per-channel mean subtracted after scaling to ``[0, 1]`` (ImageNet, as MAE).
        image_std: per-channel std divided by after subtracting ``image_mean`` (ImageNet, as MAE).
    """

    out_dim: int = 384
    pretrained: str | None = None
    trainable: bool | None = None
    image_size: int = 224
    patch_size: int = 16
    hidden_size: int = 768
    num_layers: int = 12
    num_heads: int = 12
    intermediate_size: int = 3072
    num_latents: int = 6
    resampler_depth: int = 3
    resampler_heads: int = 8
    resampler_dim_head: int = 64
    use_wrist: bool = True
    use_cls: bool = True
    image_mean: tuple[float, float, float] = IMAGENET_MEAN
    image_std: tuple[float, float, float] = IMAGENET_STD

    @property
    def num_cameras(self) -> int:
        return 2 if self.use_wrist else 1

    @property
    def tokens_per_camera(self) -> int:
        return self.num_latents + int(self.use_cls)

    @property
    def num_tokens(self) -> int:
        """``N_img``: tokens written per sample (all cameras)."""
        return self.num_cameras * self.tokens_per_camera


def build_vit(config: ImageEncoderConfig) -> ViTMAEModel:
    """The MAE ViT of ``config``: ``from_pretrained`` when ``config.pretrained`` is set, else random init.

    ``mask_ratio`` is forced to 0 so every patch is kept.

    Example:
        >>> cfg = ImageEncoderConfig(image_size=32, patch_size=8, hidden_size=32, num_layers=1,
        ...                          num_heads=2, intermediate_size=64)
        >>> build_vit(cfg).config.mask_ratio
        0.0
    """
    if config.pretrained is not None:
        return ViTMAEModel.from_pretrained(
            config.pretrained, mask_ratio=0.0, attn_implementation=HF_ATTENTION
        )
    vit_config = ViTMAEConfig(
        hidden_size=config.hidden_size,
        num_hidden_layers=config.num_layers,
        num_attention_heads=config.num_heads,
        intermediate_size=config.intermediate_size,
        image_size=config.image_size,
        patch_size=config.patch_size,
        mask_ratio=0.0,
    )
    vit_config._attn_implementation = HF_ATTENTION  # SDPA, matmuls when training on CPU
    return ViTMAEModel(vit_config)


def vit_from_config(hf_config: ViTMAEConfig) -> ViTMAEModel:
    """A random-init MAE ViT of ``hf_config``'s architecture (e.g. a saved policy's, whose weights are
    loaded next), unmasked and with the same attention as :func:`build_vit`.

    Example:
        >>> cfg = ImageEncoderConfig(image_size=32, patch_size=16, hidden_size=32, num_layers=1, num_heads=2,
        ...                          intermediate_size=64)
        >>> vit_from_config(build_vit(cfg).config).config.hidden_size
        32
    """
    hf_config.mask_ratio = 0.0
    hf_config._attn_implementation = HF_ATTENTION
    return ViTMAEModel(hf_config)


class ImageEncoderNet(nn.Module):
    """Tensor-level encoder: one image tensor per camera ``[..., 3, H, W]`` -> ``[..., N_img, D]``.

    Images are uint8 in ``[0, 255]`` or floating point in ``[0, 1]``; any ``H, W`` (resized).

    Example:
        >>> cfg = ImageEncoderConfig(out_dim=16, image_size=32, patch_size=8, hidden_size=32, num_layers=1,
        ...                          num_heads=2, intermediate_size=64, num_latents=2, resampler_depth=1,
        ...                          resampler_heads=2, resampler_dim_head=16, use_wrist=False)
        >>> ImageEncoderNet(cfg)(torch.zeros(3, 32, 32, dtype=torch.uint8)).shape
        torch.Size([3, 16])
    """

    def __init__(self, config: ImageEncoderConfig | None = None, vit: ViTMAEModel | None = None) -> None:
        super().__init__()
        self.config = config = config or ImageEncoderConfig()
        self.vit = vit if vit is not None else build_vit(config)
        self.vit.config.mask_ratio = 0.0
        vit_cfg = self.vit.config
        self.image_size = _pair(vit_cfg.image_size)
        self.trainable = config.trainable if config.trainable is not None else config.pretrained is None
        if not self.trainable:
            self.vit.requires_grad_(False)
            self.vit.eval()
        width = vit_cfg.hidden_size
        self.resampler = PerceiverResamplerNet(
            PerceiverResamplerConfig(
                dim=width,
                depth=config.resampler_depth,
                num_latents=config.num_latents,
                heads=config.resampler_heads,
                dim_head=config.resampler_dim_head,
            )
        )
        n_cam = config.num_cameras
        self.proj_latents = nn.ModuleList(nn.Linear(width, config.out_dim) for _ in range(n_cam))
        self.proj_cls = nn.ModuleList(
            nn.Linear(width, config.out_dim) for _ in range(n_cam if config.use_cls else 0)
        )
        self.register_buffer("mean", torch.tensor(config.image_mean).view(3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(config.image_std).view(3, 1, 1), persistent=False)

    @property
    def num_tokens(self) -> int:
        return self.config.num_tokens

    def train(self, mode: bool = True) -> ImageEncoderNet:
        super().train(mode)
        if not self.trainable:
            self.vit.eval()
        return self

    def preprocess(self, images: torch.Tensor) -> torch.Tensor:
        """``[N, 3, H, W]`` uint8 or ``[0, 1]`` float -> normalised float at the ViT's input size."""
        x = images.float() / 255.0 if images.dtype == torch.uint8 else images.float()
        if tuple(x.shape[-2:]) != self.image_size:
            x = F.interpolate(x, size=self.image_size, mode="bilinear", align_corners=False, antialias=True)
        return (x - self.mean) / self.std

    def vit_tokens(self, pixels: torch.Tensor) -> torch.Tensor:
        """Normalised pixels ``[N, 3, h, w]`` -> ViT output ``[N, 1 + P, width]`` (CLS first, raster order)."""
        n_patch = self.vit.embeddings.patch_embeddings.num_patches
        # ViTMAE shuffles patches by argsort(noise) even at mask_ratio 0: increasing noise = identity order.
        noise = torch.arange(n_patch, device=pixels.device, dtype=torch.float32).expand(pixels.shape[0], -1)
        with torch.set_grad_enabled(self.trainable and torch.is_grad_enabled()):
            out = self.vit(pixel_values=pixels.to(self.mean.dtype), noise=noise)
        return out.last_hidden_state

    def forward(self, *cameras: torch.Tensor) -> torch.Tensor:
        """One ``[..., 3, H, W]`` tensor per camera (same leading dims) -> ``[..., N_img, D]``."""
        if len(cameras) != self.config.num_cameras:
            raise StemVLAInputError(
                f"ImageEncoderNet: expected {self.config.num_cameras} camera tensors, got {len(cameras)}"
            )
        lead = cameras[0].shape[:-3]
        flat = [cam.reshape(-1, *cam.shape[-3:]) for cam in cameras]
        sizes = {tuple(f.shape[-2:]) for f in flat}
        if len(sizes) == 1:  # one ViT call for all cameras
            hidden = self.vit_tokens(self.preprocess(torch.cat(flat))).split([f.shape[0] for f in flat])
        else:
            hidden = [self.vit_tokens(self.preprocess(f)) for f in flat]
        tokens = []
        for cam, h in enumerate(hidden):
            h = h.to(self.proj_latents[cam].weight.dtype)
            tokens.append(self.proj_latents[cam](self.resampler(h[:, 1:])))
            if self.config.use_cls:
                tokens.append(self.proj_cls[cam](h[:, :1]))
        out = torch.cat(tokens, dim=1)
        return out.reshape(*lead, *out.shape[1:])


class ImageEncoder(TensorDictModuleBase):
    """TensorDict image encoder: ``IMAGE`` (+ ``WRIST_IMAGE``) uint8 ``[..., 3, H, W]`` -> ``TOKENS_IMAGE``.

    Writes ``[..., N_img, D]`` with ``N_img = cameras * (num_latents + use_cls)``.

    Example:
        >>> enc = ImageEncoder.from_config(out_dim=16, image_size=32, patch_size=8, hidden_size=32,
        ...     num_layers=1, num_heads=2, intermediate_size=64, num_latents=2, resampler_depth=1,
        ...     resampler_heads=2, resampler_dim_head=16, use_wrist=False, use_cls=False)
        >>> from tensordict import TensorDict
        >>> enc(TensorDict({keys.IMAGE: torch.zeros(3, 32, 32, dtype=torch.uint8)}))[keys.TOKENS_IMAGE].shape
        torch.Size([2, 16])
    """

    def __init__(
        self,
        config: ImageEncoderConfig | None = None,
        *,
        image_key: NestedKey = keys.IMAGE,
        wrist_image_key: NestedKey = keys.WRIST_IMAGE,
        out_key: NestedKey = keys.TOKENS_IMAGE,
        vit: ViTMAEModel | None = None,
    ) -> None:
        super().__init__()
        self.net = ImageEncoderNet(config, vit=vit)
        self.config = self.net.config
        self.camera_keys = [image_key, wrist_image_key] if self.config.use_wrist else [image_key]
        self.in_keys = list(self.camera_keys)
        self.out_keys = [out_key]

    @classmethod
    def from_config(cls, config: ImageEncoderConfig | None = None, **kwargs) -> ImageEncoder:
        """Build from a config; keyword arguments that are config fields override it, others go to ``__init__``."""
        config, kwargs = split_config_overrides(config or ImageEncoderConfig(), kwargs)
        return cls(config, **kwargs)

    @classmethod
    def from_pretrained(
        cls, pretrained: str, config: ImageEncoderConfig | None = None, **kwargs
    ) -> ImageEncoder:
        """Load the ViT with ``ViTMAEModel.from_pretrained(pretrained)`` (hub id, HF cache or local dir)."""
        config, kwargs = split_config_overrides(config or ImageEncoderConfig(), kwargs)
        return cls(dataclasses.replace(config, pretrained=pretrained), **kwargs)

    @property
    def num_tokens(self) -> int:
        return self.net.num_tokens

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        name = type(self).__name__
        images = [
            check_tensor(tensordict, key, trailing_shape=(3, None, None), dtype=_IMAGE_DTYPES, module=name)
            for key in self.camera_keys
        ]
        for key, img in zip(self.camera_keys[1:], images[1:]):
            if img.shape[:-3] != images[0].shape[:-3]:
                raise StemVLAInputError(
                    f"{name}: input {key!r} expected leading dims {list(images[0].shape[:-3])} "
                    f"(as {self.camera_keys[0]!r}), got {list(img.shape[:-3])}"
                )
        tensordict.set(self.out_keys[0], self.net(*images))
        return tensordict


_IMAGE_DTYPES = (torch.uint8, torch.float32, torch.float16, torch.bfloat16)


def _pair(size: int | tuple[int, int] | list[int]) -> tuple[int, int]:
    return (size, size) if isinstance(size, int) else (int(size[0]), int(size[1]))


def split_config_overrides(config, kwargs: dict) -> tuple:
    """Split ``kwargs`` into dataclass-field overrides (applied to a copy of ``config``) and the rest.

    Example:
        >>> split_config_overrides(ImageEncoderConfig(), {"out_dim": 8, "out_key": "x"})[1]
        {'out_key': 'x'}
    """
    names = {f.name for f in dataclasses.fields(config)}
    overrides = {k: kwargs.pop(k) for k in list(kwargs) if k in names}
    return dataclasses.replace(config, **overrides), kwargs
