"""The files of a saved policy (``save_pretrained`` / ``from_pretrained``) and how its parts are rebuilt.

A saved policy is a directory (local, or a Hugging Face hub repo)::

    config.json          the flat StemVLAConfig (StemVLAConfig.to_dict())
    model.safetensors    every weight and buffer, normalization statistics included; the
                         normalizer modes in the file's metadata
    text_encoder/        only when the config names pretrained parts: the CLIP text config and
    image_encoder/       tokenizer, the MAE ViT config (architectures, no weights)
    README.md            the model card (huggingface_hub's)

Loading never fetches the pretrained weights that ``model.safetensors`` overwrites: the pretrained
blocks are rebuilt random-init from the architectures saved here (VGGT from its config), then the
state dict is loaded. Training state (optimizer, trainer state, dataset statistics) is kept apart by
the recipes, next to these files.

Example:
    >>> from stemvla.modules.text_encoder import TextEncoderConfig
    >>> cfg = TextEncoderConfig(out_dim=8, pretrained="openai/clip-vit-base-patch32")
    >>> text_encoder_from_dir(cfg, None)
    Traceback (most recent call last):
    ...
    FileNotFoundError: no parts_dir: no saved text encoder architecture; the config names pretrained='openai/clip-vit-base-patch32', so a random-init build needs the directory save_pretrained wrote (or build with load_pretrained=True)
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from stemvla.modules.image_encoder import ImageEncoder, ImageEncoderConfig, vit_from_config
from stemvla.modules.text_encoder import (
    TextEncoder,
    TextEncoderConfig,
    build_tokenizer,
    clip_text_from_config,
)

__all__ = [
    "CONFIG_FILE",
    "IMAGE_DIR",
    "TEXT_DIR",
    "WEIGHTS_FILE",
    "image_encoder_from_dir",
    "resolve_pretrained_dir",
    "save_encoder_parts",
    "text_encoder_from_dir",
]

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
TEXT_DIR = "text_encoder"
IMAGE_DIR = "image_encoder"
TOKENIZER_FILE = "tokenizer_config.json"

MODEL_CARD = """---
{{ card_data }}
---

A [StemVLA](https://arxiv.org/abs/2602.23721) vision-language-action policy for LIBERO manipulation:
`config.json` (the model config) and `model.safetensors` (weights and normalization statistics).

```python
from stemvla.policy import StemVLAPolicy

policy = StemVLAPolicy.from_pretrained("<this directory or repo id>")
```
"""


def save_encoder_parts(directory: Path, text: TextEncoder | None, image: ImageEncoder | None) -> list[str]:
    """Write what rebuilding the pretrained encoders needs besides their weights; returns the folders.

    The CLIP text config when ``text`` is pretrained, its tokenizer whenever it is a ``transformers``
    one, the MAE ViT config when ``image`` is pretrained.
    """
    written = []
    if text is not None:
        tokenizer = text.net.tokenizer
        if text.config.pretrained is not None:
            text.net.clip.config.save_pretrained(directory / TEXT_DIR)
        if hasattr(tokenizer, "save_pretrained"):
            tokenizer.save_pretrained(directory / TEXT_DIR)
        if (directory / TEXT_DIR).is_dir():
            written.append(TEXT_DIR)
    if image is not None and image.config.pretrained is not None:
        image.net.vit.config.save_pretrained(directory / IMAGE_DIR)
        written.append(IMAGE_DIR)
    return written


def text_encoder_from_dir(config: TextEncoderConfig, directory: str | Path | None) -> TextEncoder:
    """A :class:`TextEncoder` of ``config`` whose pretrained CLIP model and tokenizer come from
    ``directory/text_encoder`` (random-init weights, to be overwritten); ``config`` without
    ``pretrained`` builds as usual."""
    saved = _parts(directory, TEXT_DIR)
    if config.pretrained is not None:
        saved = _required(saved, "text encoder", config)
    has_tokenizer = saved is not None and (saved / TOKENIZER_FILE).is_file()
    tokenizer = _saved_tokenizer(saved) if has_tokenizer else build_tokenizer(config)
    if config.pretrained is None:
        return TextEncoder(config, tokenizer=tokenizer)
    from transformers import CLIPTextConfig

    clip = clip_text_from_config(CLIPTextConfig.from_pretrained(saved))
    return TextEncoder(config, clip=clip, tokenizer=tokenizer)


def image_encoder_from_dir(config: ImageEncoderConfig, directory: str | Path | None) -> ImageEncoder:
    """An :class:`ImageEncoder` of ``config`` whose pretrained ViT's architecture comes from
    ``directory/image_encoder`` (random-init weights, to be overwritten)."""
    if config.pretrained is None:
        return ImageEncoder(config)
    from transformers import ViTMAEConfig

    saved = _required(_parts(directory, IMAGE_DIR), "image encoder", config)
    return ImageEncoder(config, vit=vit_from_config(ViTMAEConfig.from_pretrained(saved)))


def resolve_pretrained_dir(model_id: str | Path, **hub_kwargs: Any) -> Path:
    """A local directory for a saved policy: ``model_id`` itself, or its hub snapshot
    (``huggingface_hub.snapshot_download``; honours ``HF_HUB_OFFLINE`` and the HF cache).

    Example:
        >>> resolve_pretrained_dir("/tmp")
        PosixPath('/tmp')
    """
    path = Path(model_id).expanduser()
    if path.is_dir():
        return path
    from huggingface_hub import snapshot_download

    patterns = [CONFIG_FILE, WEIGHTS_FILE, f"{TEXT_DIR}/*", f"{IMAGE_DIR}/*"]
    return Path(snapshot_download(repo_id=str(model_id), allow_patterns=patterns, **hub_kwargs))


def _parts(directory: str | Path | None, name: str) -> Path | None:
    return Path(directory) / name if directory is not None else None


def _saved_tokenizer(saved: Path) -> Any:
    from transformers import CLIPTokenizer  # as build_tokenizer loads it

    return CLIPTokenizer.from_pretrained(saved)


def _required(saved: Path | None, what: str, config: Any) -> Path:
    if saved is None or not (saved / CONFIG_FILE).is_file():
        raise FileNotFoundError(
            f"{saved or 'no parts_dir'}: no saved {what} architecture; the config names "
            f"pretrained={config.pretrained!r}, so a random-init build needs the directory save_pretrained "
            f"wrote (or build with load_pretrained=True)"
        )
    return saved
