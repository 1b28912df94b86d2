"""Text encoder: CLIP text transformer (``transformers.CLIPTextModel``), pooled output -> Linear to D.

The instruction (``INSTRUCTION``, a ``NonTensorData``/``NonTensorStack`` of strings, any batch
dims) is tokenised, encoded, pooled at the EOS token and projected to ``TOKENS_TEXT [..., 1, D]``.
A precomputed pooled embedding under ``TEXT_EMBEDDING [..., E]`` skips the tokenizer and the CLIP
model (only the projection runs).

Weights: ``pretrained`` (hub id such as ``"openai/clip-vit-base-patch32"``, HF cache or local dir)
goes through ``CLIPTextModel.from_pretrained`` and ``CLIPTokenizer.from_pretrained`` (frozen by
default); without it a random-init CLIP text model is built from the config sizes together with the
download-free :class:`ByteTokenizer` (used by the tiny/small presets). A frozen CLIP keeps an LRU
cache of pooled embeddings per string, since instructions repeat.

Example:
    >>> from tensordict import TensorDict
    >>> from stemvla import keys
    >>> from stemvla.modules.text_encoder import TextEncoder
    >>> enc = TextEncoder.from_config(out_dim=16, hidden_size=32, num_layers=1, num_heads=2,
    ...                               intermediate_size=64, trainable=False)
    >>> td = TensorDict(batch_size=[2])
    >>> td[keys.INSTRUCTION] = "pick up the bowl"
    >>> enc(td)[keys.TOKENS_TEXT].shape
    torch.Size([2, 1, 16])
"""

from __future__ import annotations

import dataclasses
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import NonTensorData, NonTensorStack, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from transformers import CLIPTextConfig, CLIPTextModel

from stemvla import keys
from stemvla._checks import NestedKey, StemVLAInputError, check_tensor
from stemvla.modules.attention import HF_ATTENTION
from stemvla.modules.image_encoder import split_config_overrides


class ByteTokenizer:
    """Download-free UTF-8 byte tokenizer for the tiny/small presets (random-init CLIP text model).

    Ids: bytes ``0..255``, then ``PAD=256``, ``BOS=257``, ``EOS=258`` (``vocab_size=259``). Each text
    becomes ``[BOS, bytes..., EOS]``, truncated to ``max_length`` (EOS kept) and padded with PAD to
    the longest text (or to ``max_length`` with ``padding="max_length"``). Called like a
    ``transformers`` tokenizer.

    Example:
        >>> tok = ByteTokenizer(max_length=8)
        >>> tok(["hi", "hello world"])["input_ids"].tolist()
        [[257, 104, 105, 258, 256, 256, 256, 256], [257, 104, 101, 108, 108, 111, 32, 258]]
    """

    pad_token_id = 256
    bos_token_id = 257
    eos_token_id = 258
    vocab_size = 259

    def __init__(self, max_length: int = 128) -> None:
        if max_length < 2:
            raise ValueError(f"ByteTokenizer: max_length must be >= 2, got {max_length}")
        self.model_max_length = max_length

    def __call__(
        self,
        texts: str | Sequence[str],
        *,
        padding: bool | str = "longest",
        truncation: bool = True,
        max_length: int | None = None,
        return_tensors: str = "pt",
    ) -> dict[str, torch.Tensor]:
        """Tokenise ``texts``; returns ``input_ids`` and ``attention_mask`` (long ``[N, L]``)."""
        if isinstance(texts, str):
            texts = [texts]
        limit = max_length or self.model_max_length
        rows = []
        for text in texts:
            body = list(text.encode("utf-8"))
            if truncation:
                body = body[: limit - 2]
            rows.append([self.bos_token_id, *body, self.eos_token_id])
        length = limit if padding == "max_length" else max(len(r) for r in rows)
        ids = torch.full((len(rows), length), self.pad_token_id, dtype=torch.long)
        mask = torch.zeros((len(rows), length), dtype=torch.long)
        for i, row in enumerate(rows):
            ids[i, : len(row)] = torch.tensor(row)
            mask[i, : len(row)] = 1
        return {"input_ids": ids, "attention_mask": mask}


@dataclass
class TextEncoderConfig:
    """Sizes of a :class:`TextEncoder`.

    Attributes:
        out_dim: output token width ``D``.
        pretrained: hub id or local dir for ``CLIPTextModel.from_pretrained``; ``None`` = random init.
        tokenizer: ``"byte"`` for :class:`ByteTokenizer`, a hub id / dir for ``CLIPTokenizer``;
            ``None`` means ``pretrained`` if set, else ``"byte"``.
        trainable: train the CLIP model; ``None`` means trainable iff ``pretrained`` is ``None``.
        hidden_size: token width of a random-init CLIP text model.
        num_layers: number of transformer layers of a random-init CLIP text model.
        num_heads: attention heads per layer of a random-init CLIP text model.
        intermediate_size: hidden width of each layer's MLP of a random-init CLIP text model.
        vocab_size: random-init token table size (at least the tokenizer's: 259 for bytes); 49408 with
            ``max_length=77`` mirrors CLIP ViT-B/32's text tower, e.g. for meta-device parameter counts.
        max_length: token limit (capped by the model's position embeddings).
        cache_size: pooled embeddings kept per string when frozen (0 disables the cache).
    """

    out_dim: int = 384
    pretrained: str | None = None
    tokenizer: str | None = None
    trainable: bool | None = None
    hidden_size: int = 512
    num_layers: int = 12
    num_heads: int = 8
    intermediate_size: int = 2048
    vocab_size: int = ByteTokenizer.vocab_size
    max_length: int = 128
    cache_size: int = 1024


def build_clip_text(config: TextEncoderConfig, tokenizer: Any | None = None) -> CLIPTextModel:
    """``CLIPTextModel.from_pretrained(config.pretrained)``, or a random-init model sized for ``tokenizer``.

    The random-init model takes its special-token ids from ``tokenizer`` (default: :class:`ByteTokenizer`)
    and sets ``eos_token_id`` accordingly, so CLIP pools at that tokenizer's EOS token.

    Example:
        >>> cfg = TextEncoderConfig(hidden_size=16, num_layers=1, num_heads=2, intermediate_size=32)
        >>> build_clip_text(cfg).config.eos_token_id
        258
    """
    if config.pretrained is not None:
        return CLIPTextModel.from_pretrained(config.pretrained, attn_implementation=HF_ATTENTION)
    tokenizer = tokenizer if tokenizer is not None else ByteTokenizer(config.max_length)
    needed = len(tokenizer) if hasattr(tokenizer, "__len__") else tokenizer.vocab_size
    if config.vocab_size < needed:
        raise ValueError(
            f"TextEncoderConfig: vocab_size must be >= {needed} (the tokenizer's), got {config.vocab_size}"
        )
    text_config = CLIPTextConfig(
        vocab_size=config.vocab_size,
        hidden_size=config.hidden_size,
        intermediate_size=config.intermediate_size,
        num_hidden_layers=config.num_layers,
        num_attention_heads=config.num_heads,
        max_position_embeddings=config.max_length,
        pad_token_id=tokenizer.pad_token_id,
        bos_token_id=tokenizer.bos_token_id,
        eos_token_id=tokenizer.eos_token_id,
    )
    text_config._attn_implementation = HF_ATTENTION  # SDPA, matmuls when training on CPU
    return CLIPTextModel(text_config)


def clip_text_from_config(hf_config: CLIPTextConfig) -> CLIPTextModel:
    """A random-init CLIP text model of ``hf_config``'s architecture (e.g. a saved policy's, whose
    weights are loaded next), with the same attention as :func:`build_clip_text`.

    Example:
        >>> cfg = TextEncoderConfig(hidden_size=16, num_layers=1, num_heads=2, intermediate_size=32)
        >>> clip_text_from_config(build_clip_text(cfg).config).config.hidden_size
        16
    """
    hf_config._attn_implementation = HF_ATTENTION
    return CLIPTextModel(hf_config)


def build_tokenizer(config: TextEncoderConfig) -> Any:
    """The tokenizer named by ``config.tokenizer`` (see :class:`TextEncoderConfig`).

    Example:
        >>> type(build_tokenizer(TextEncoderConfig())).__name__
        'ByteTokenizer'
    """
    source = config.tokenizer or config.pretrained or "byte"
    if source == "byte":
        return ByteTokenizer(config.max_length)
    from transformers import CLIPTokenizer

    return CLIPTokenizer.from_pretrained(source)


class TextEncoderNet(nn.Module):
    """Tensor-level text encoder: a list of strings -> ``[N, 1, D]``.

    :meth:`embed` returns the pooled CLIP output ``[N, E]`` (the value cached under
    ``TEXT_EMBEDDING``); :meth:`project` maps such embeddings to tokens.

    Example:
        >>> cfg = TextEncoderConfig(out_dim=8, hidden_size=16, num_layers=1, num_heads=2, intermediate_size=32)
        >>> TextEncoderNet(cfg)(["open the drawer", "open the drawer"]).shape
        torch.Size([2, 1, 8])
    """

    def __init__(
        self,
        config: TextEncoderConfig | None = None,
        *,
        clip: CLIPTextModel | None = None,
        tokenizer: Any | None = None,
    ) -> None:
        super().__init__()
        self.config = config = config or TextEncoderConfig()
        self.tokenizer = tokenizer if tokenizer is not None else build_tokenizer(config)
        self.clip = clip if clip is not None else build_clip_text(config, self.tokenizer)
        self.max_length = min(config.max_length, self.clip.config.max_position_embeddings)
        self.trainable = config.trainable if config.trainable is not None else config.pretrained is None
        if not self.trainable:
            self.clip.requires_grad_(False)
            self.clip.eval()
        self.embed_dim = self.clip.config.hidden_size
        self.proj = nn.Linear(self.embed_dim, config.out_dim)
        self._cache: OrderedDict[str, torch.Tensor] = OrderedDict()
        self.cache_hits = 0
        self.cache_misses = 0
        self.register_load_state_dict_post_hook(_clear_cache_hook)

    @property
    def uses_cache(self) -> bool:
        return not self.trainable and self.config.cache_size > 0

    def clear_cache(self) -> None:
        """Forget cached embeddings (done automatically on ``load_state_dict`` and device/dtype moves)."""
        if hasattr(self, "_cache"):
            self._cache.clear()

    def _apply(self, fn, recurse: bool = True):
        self.clear_cache()
        return super()._apply(fn, recurse)

    def train(self, mode: bool = True) -> TextEncoderNet:
        super().train(mode)
        if not self.trainable:
            self.clip.eval()
        return self

    def _encode(self, texts: list[str]) -> torch.Tensor:
        device = self.proj.weight.device
        batch = self.tokenizer(
            texts, padding="longest", truncation=True, max_length=self.max_length, return_tensors="pt"
        )
        with torch.set_grad_enabled(self.trainable and torch.is_grad_enabled()):
            out = self.clip(
                input_ids=batch["input_ids"].to(device), attention_mask=batch["attention_mask"].to(device)
            )
        return out.pooler_output

    def embed(self, texts: Sequence[str]) -> torch.Tensor:
        """Pooled CLIP embeddings ``[N, E]``; each distinct string is encoded once (and cached if frozen)."""
        texts = list(texts)
        unique = list(dict.fromkeys(texts))
        if not self.uses_cache:
            emb = self._encode(unique)
        else:
            missing = [t for t in unique if t not in self._cache]
            self.cache_hits += len(unique) - len(missing)
            self.cache_misses += len(missing)
            if missing:
                for text, e in zip(missing, self._encode(missing)):
                    self._cache[text] = e.detach()
            for text in unique:
                self._cache.move_to_end(text)
            emb = torch.stack([self._cache[t] for t in unique])
            while len(self._cache) > self.config.cache_size:
                self._cache.popitem(last=False)
        index = {t: i for i, t in enumerate(unique)}
        return emb[torch.tensor([index[t] for t in texts], device=emb.device)]

    def project(self, embedding: torch.Tensor) -> torch.Tensor:
        """Pooled embeddings ``[..., E]`` -> tokens ``[..., 1, D]``."""
        return self.proj(embedding.to(self.proj.weight.dtype)).unsqueeze(-2)

    def forward(self, texts: Sequence[str]) -> torch.Tensor:
        return self.project(self.embed(texts))


def _split(config: TextEncoderConfig | None, kwargs: dict) -> tuple[TextEncoderConfig, dict]:
    # ``tokenizer`` is a config field (a name) and an ``__init__`` argument (an object).
    obj = kwargs.pop("tokenizer") if not isinstance(kwargs.get("tokenizer", ""), str) else None
    config, kwargs = split_config_overrides(config or TextEncoderConfig(), kwargs)
    return config, {**kwargs, "tokenizer": obj} if obj is not None else kwargs


def _clear_cache_hook(module: TextEncoderNet, incompatible_keys: Any) -> None:
    module.clear_cache()


class TextEncoder(TensorDictModuleBase):
    """TensorDict text encoder: ``INSTRUCTION`` strings (or ``TEXT_EMBEDDING``) -> ``TOKENS_TEXT [..., 1, D]``.

    If ``embedding_key`` is present it is used and the CLIP model is skipped.

    Example:
        >>> enc = TextEncoder.from_config(out_dim=8, hidden_size=16, num_layers=1, num_heads=2,
        ...                               intermediate_size=32)
        >>> from tensordict import TensorDict
        >>> td = TensorDict({keys.TEXT_EMBEDDING: torch.zeros(4, 16)}, [4])
        >>> enc(td)[keys.TOKENS_TEXT].shape
        torch.Size([4, 1, 8])
    """

    def __init__(
        self,
        config: TextEncoderConfig | None = None,
        *,
        instruction_key: NestedKey = keys.INSTRUCTION,
        embedding_key: NestedKey = keys.TEXT_EMBEDDING,
        out_key: NestedKey = keys.TOKENS_TEXT,
        clip: CLIPTextModel | None = None,
        tokenizer: Any | None = None,
    ) -> None:
        super().__init__()
        self.net = TextEncoderNet(config, clip=clip, tokenizer=tokenizer)
        self.config = self.net.config
        self.instruction_key = instruction_key
        self.embedding_key = embedding_key
        self.in_keys = [instruction_key, embedding_key]
        self.out_keys = [out_key]

    @classmethod
    def from_config(cls, config: TextEncoderConfig | None = None, **kwargs) -> TextEncoder:
        """Build from a config; keyword arguments that are config fields override it, others go to ``__init__``."""
        config, kwargs = _split(config, kwargs)
        return cls(config, **kwargs)

    @classmethod
    def from_pretrained(
        cls, pretrained: str, config: TextEncoderConfig | None = None, **kwargs
    ) -> TextEncoder:
        """Load CLIP text weights (and, unless ``tokenizer`` says otherwise, its tokenizer) from ``pretrained``."""
        config, kwargs = _split(config, kwargs)
        return cls(dataclasses.replace(config, pretrained=pretrained), **kwargs)

    @property
    def embed_dim(self) -> int:
        """``E``: width of ``TEXT_EMBEDDING``."""
        return self.net.embed_dim

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        name = type(self).__name__
        if self.embedding_key in tensordict.keys(include_nested=True):
            emb = check_tensor(
                tensordict, self.embedding_key, trailing_shape=(self.embed_dim,), floating=True, module=name
            )
            tokens = self.net.project(emb)
        else:
            texts, lead = instruction_strings(tensordict, self.instruction_key, module=name)
            tokens = self.net(texts).reshape(*lead, 1, self.config.out_dim)
        tensordict.set(self.out_keys[0], tokens)
        return tensordict


def instruction_strings(
    tensordict: TensorDictBase, key: NestedKey, *, module: str = "StemVLA"
) -> tuple[list[str], torch.Size]:
    """Flat list of the strings under ``key`` and their batch shape (``NonTensorData``/``Stack`` or ``str``).

    Example:
        >>> from tensordict import TensorDict
        >>> td = TensorDict(batch_size=[2])
        >>> td["language_instruction"] = "go"
        >>> instruction_strings(td, "language_instruction")
        (['go', 'go'], torch.Size([2]))
    """
    value = tensordict.get(key, None)
    if value is None:
        present = sorted(str(k) for k in tensordict.keys(include_nested=True, leaves_only=True))
        raise StemVLAInputError(f"{module}: missing input key {key!r}; the tensordict has keys {present}")
    if isinstance(value, (NonTensorData, NonTensorStack)):
        lead = value.batch_size
        data = value.tolist()
    elif isinstance(value, str):
        lead, data = torch.Size([]), value
    else:
        raise StemVLAInputError(
            f"{module}: input {key!r} expected str or NonTensorData/NonTensorStack of str, "
            f"got {type(value).__name__}"
        )
    flat = _flatten(data)
    if len(flat) != lead.numel() or not all(isinstance(s, str) for s in flat):
        kinds = sorted({type(s).__name__ for s in flat})
        raise StemVLAInputError(
            f"{module}: input {key!r} expected {lead.numel()} strings (batch {list(lead)}), "
            f"got {len(flat)} values of type {kinds}"
        )
    return flat, lead


def _flatten(data: Any) -> list:
    if isinstance(data, (list, tuple)):
        return [x for item in data for x in _flatten(item)]
    return [data]
