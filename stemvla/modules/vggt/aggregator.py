"""The VGGT Aggregator: DINOv2 patch tokens plus camera and register tokens, then alternating
frame and global attention blocks; :meth:`VGGTAggregator.from_pretrained` loads released weights."""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from pathlib import Path

import torch
from torch import nn
from torch.utils.checkpoint import checkpoint

from stemvla._checks import StemVLAInputError, check_value
from stemvla.modules.vggt.checkpoint import (
    DEFAULT_HUB_ID,
    check_state_dict,
    load_aggregator_state,
    resolve_checkpoint,
)
from stemvla.modules.vggt.config import VGGTAggregatorConfig
from stemvla.modules.vggt.layers import Block, RopeTables, rope_positions, rope_tables
from stemvla.modules.vggt.patch_embed import DinoV2PatchEmbed

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def _autocast(device: torch.device, dtype: torch.dtype | None) -> contextlib.AbstractContextManager:
    if dtype is None or dtype == torch.float32:
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, dtype=dtype)


def _first_frame_expand(token: torch.Tensor, batch: int, frames: int) -> torch.Tensor:
    """``token [1, 2, n, C]`` -> ``[B*S, n, C]``: variant 0 for frame 0, variant 1 for the others."""
    first = token[:, :1].expand(batch, 1, *token.shape[2:])
    rest = token[:, 1:].expand(batch, frames - 1, *token.shape[2:])
    return torch.cat([first, rest], dim=1).reshape(batch * frames, *token.shape[2:])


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
        check_state_dict(model, state, file)
        state = {k: v.to(dtype) if v.is_floating_point() else v for k, v in state.items()}
        model.load_state_dict(state, strict=True, assign=True)
        model._set_norm_buffers(device=torch.device("cpu"))
        model = model.to(device)
        return model.freeze() if frozen else model.unfreeze()
