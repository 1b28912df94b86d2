"""VGGT Aggregator (the 3-D geometry backbone of VGGT-1B), written from the architecture contract.

Why hand-written: no well-kept library ships the VGGT Aggregator as an importable module (the
reference lives in a research repository that is not packaged, and the hub checkpoint needs that
code). This package rebuilds it from ``shared/reference/vggt/README.md`` so that

* its ``state_dict`` has exactly the keys and shapes of the ``aggregator.*`` part of the released
  VGGT-1B checkpoint, so :meth:`VGGTAggregator.from_pretrained` loads ``model.pt`` strictly;
* it reproduces the reference numbers in float32 (fixtures in ``shared/reference/vggt``).

The pieces, in order: ImageNet normalisation, a DINOv2 ViT/14 with registers as patch embed (its
position embedding resized bicubic + antialias), camera and register tokens (one variant for the
first frame of each sequence, one for the others), then ``depth`` alternating frame/global
attention blocks with QK-norm and 2-D RoPE. Layer ``i`` of the output is
``cat(frame_block_i output, global_block_i output)`` as ``[B, S, P, 2C]``; only the layers asked for
are kept and the forward stops after the last of them.

:class:`VGGTFeaturesNet` turns frames ``[..., 3, H, W]`` into per-frame patch features (each frame
is its own one-frame scene, so features can be cached), and :class:`VGGTFeatures` wraps it as a
TensorDict module (``("history","image")`` -> ``("history","geometry")``).

Modules: :mod:`.config` (the sizes), :mod:`.layers` (attention, MLP, RoPE, block),
:mod:`.patch_embed` (DINOv2), :mod:`.aggregator`, :mod:`.checkpoint` (finding and reading weights),
:mod:`.encoder` (per-frame features and the TensorDict wrapper).

Example:
    >>> import torch
    >>> from stemvla.modules.vggt import VGGTAggregator, VGGTAggregatorConfig
    >>> agg = VGGTAggregator(VGGTAggregatorConfig.tiny())
    >>> outs, start = agg(torch.rand(1, 2, 3, 42, 56), layers=(0, 2))
    >>> sorted(outs), outs[2].shape, start
    ([0, 2], torch.Size([1, 2, 17, 64]), 5)
"""

from stemvla.modules.vggt.aggregator import IMAGENET_MEAN, IMAGENET_STD, VGGTAggregator
from stemvla.modules.vggt.checkpoint import (
    DEFAULT_HUB_ID,
    HEAD_PREFIXES,
    VGGTCheckpointError,
    load_aggregator_state,
    resolve_checkpoint,
)
from stemvla.modules.vggt.config import DPT_LAYERS, DinoV2Config, VGGTAggregatorConfig
from stemvla.modules.vggt.encoder import VGGTFeatures, VGGTFeaturesNet, check_frames
from stemvla.modules.vggt.layers import (
    Block,
    LayerScale,
    Mlp,
    RopeTables,
    SelfAttention,
    apply_rope,
    rope_positions,
    rope_tables,
)
from stemvla.modules.vggt.patch_embed import DinoV2PatchEmbed

__all__ = [
    "DEFAULT_HUB_ID",
    "DPT_LAYERS",
    "HEAD_PREFIXES",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "Block",
    "DinoV2Config",
    "DinoV2PatchEmbed",
    "LayerScale",
    "Mlp",
    "RopeTables",
    "SelfAttention",
    "VGGTAggregator",
    "VGGTAggregatorConfig",
    "VGGTCheckpointError",
    "VGGTFeaturesNet",
    "VGGTFeatures",
    "apply_rope",
    "check_frames",
    "load_aggregator_state",
    "resolve_checkpoint",
    "rope_positions",
    "rope_tables",
]
