"""StemVLA blocks: each a tensor-level ``nn.Module`` plus a TensorDict wrapper with declared keys.

A leaf package: it imports :mod:`stemvla.keys`, :mod:`stemvla._checks`, torch, tensordict and transformers,
nothing else of StemVLA. The assembled policy is :mod:`stemvla.policy`.
"""

from stemvla.modules.actors import ChainActor, DiTActor, FlowMatchingActor
from stemvla.modules.backbone import StemBackbone, StemBackboneConfig, StemBackboneNet
from stemvla.modules.heads import ForesightDecoderConfig, FutureGeometryHead, FutureImageHead
from stemvla.modules.history_encoder import HistoryEncoder, HistoryEncoderNet
from stemvla.modules.image_encoder import ImageEncoder, ImageEncoderConfig, ImageEncoderNet
from stemvla.modules.resampler import PerceiverResampler, PerceiverResamplerConfig, PerceiverResamplerNet
from stemvla.modules.state_encoder import StateEncoder, StateEncoderConfig, StateEncoderNet
from stemvla.modules.text_encoder import ByteTokenizer, TextEncoder, TextEncoderConfig, TextEncoderNet
from stemvla.modules.vggt import (
    VGGTAggregator,
    VGGTAggregatorConfig,
    VGGTFeatures,
    VGGTFeaturesNet,
)
from stemvla.modules.video_former import VideoFormer, VideoFormerConfig, VideoFormerNet

__all__ = [
    "ByteTokenizer",
    "ChainActor",
    "DiTActor",
    "FlowMatchingActor",
    "ForesightDecoderConfig",
    "FutureGeometryHead",
    "FutureImageHead",
    "HistoryEncoder",
    "HistoryEncoderNet",
    "ImageEncoder",
    "ImageEncoderConfig",
    "ImageEncoderNet",
    "PerceiverResamplerNet",
    "PerceiverResamplerConfig",
    "PerceiverResampler",
    "StateEncoder",
    "StateEncoderConfig",
    "StateEncoderNet",
    "StemBackbone",
    "StemBackboneConfig",
    "StemBackboneNet",
    "TextEncoder",
    "TextEncoderConfig",
    "TextEncoderNet",
    "VGGTAggregator",
    "VGGTAggregatorConfig",
    "VGGTFeaturesNet",
    "VGGTFeatures",
    "VideoFormerNet",
    "VideoFormerConfig",
    "VideoFormer",
]
