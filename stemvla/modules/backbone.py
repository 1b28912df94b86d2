"""StemBackbone: a GPT-2 over [history, text, state, image, <spatial-geometric>, <action>] tokens.

The token sequence of one decision step is

    [ f4D history tokens (T*q) | text | state | image tokens | 9 geometry queries | q_a action queries ]

and the block-wise attention mask follows Seer/DreamVLA (DESIGN.md section 4):

* history tokens are causal over time: a token of frame i reads the history tokens of frames <= i;
* the current-step inputs (text, state, image) read every real history token and each other;
* no token reads a query token, except that the action queries may read the geometry queries;
* history frames marked as padding (``("history","mask")`` False) are read by nobody.

Each query reads itself too (a softmax row needs one key; for queries that is a no-op refinement of
its own learned embedding). The mask is passed to ``transformers.GPT2Model`` as a prepared 4-D additive
mask, which GPT-2 uses as is (no causal triangle added).

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from stemvla.modules.backbone import StemBackbone, StemBackboneConfig
    >>> cfg = StemBackboneConfig(hidden_size=32, num_layers=1, num_heads=2, num_action_queries=2,
    ...                          history_tokens_per_frame=3)
    >>> bb = StemBackbone(cfg)
    >>> td = TensorDict({
    ...     ("tokens", "history"): torch.randn(4, 2 * 3, 32), ("history", "mask"): torch.ones(4, 2, dtype=torch.bool),
    ...     ("tokens", "text"): torch.randn(4, 1, 32), ("tokens", "state"): torch.randn(4, 1, 32),
    ...     ("tokens", "image"): torch.randn(4, 5, 32)}, batch_size=[4])
    >>> out = bb(td)
    >>> out["latent", "geometry"].shape, out["latent", "action"].shape
    (torch.Size([4, 9, 32]), torch.Size([4, 2, 32]))
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from stemvla import keys
from stemvla._checks import StemVLAInputError, check_tensor
from stemvla.modules.attention import HF_ATTENTION


@dataclass
class StemBackboneConfig:
    """Sizes of the GPT-2 backbone and its learnable queries.

    Attributes:
        hidden_size: token width ``D`` of the backbone (every input token has it).
        num_layers: number of GPT-2 transformer layers.
        num_heads: attention heads per GPT-2 layer.
        num_geometry_queries: learnable ``<spatial-geometric>`` queries, read by the foresight heads.
        num_action_queries: learnable ``<action>`` queries, read by the actor.
        history_tokens_per_frame: VideoFormer latents per history frame (``q``); the causal mask
            groups the history tokens by frame with it.
        max_positions: size of GPT-2's position table, the longest token sequence.
        dropout: dropout of GPT-2's embeddings, attention and residuals.
        pretrained: a GPT-2 checkpoint directory or hub id (its token embedding ``wte`` is not used);
            ``None`` builds a random-init GPT-2 from the sizes above.
    """

    hidden_size: int = 384
    num_layers: int = 12
    num_heads: int = 12
    num_geometry_queries: int = 9
    num_action_queries: int = 1
    history_tokens_per_frame: int = 1
    max_positions: int = 1024
    dropout: float = 0.0
    pretrained: str | None = None


def build_attention_mask(
    history_frames: int,
    tokens_per_frame: int,
    num_inputs: int,
    num_geometry: int,
    num_action: int,
    history_mask: torch.Tensor | None = None,
    batch_shape: tuple[int, ...] = (),
) -> torch.Tensor:
    """Return the boolean block-wise mask ``[*batch, L, L]`` (True = the row token may read the column).

    ``history_mask`` ``[*batch, T]`` marks real history frames (False = padding before the episode start).
    """
    n_hist = history_frames * tokens_per_frame
    length = n_hist + num_inputs + num_geometry + num_action
    allowed = torch.zeros(length, length, dtype=torch.bool)
    frame_of = torch.arange(n_hist) // max(tokens_per_frame, 1)
    if n_hist:
        allowed[:n_hist, :n_hist] = frame_of[:, None] >= frame_of[None, :]
    inp = slice(n_hist, n_hist + num_inputs)
    geo = slice(n_hist + num_inputs, n_hist + num_inputs + num_geometry)
    act = slice(n_hist + num_inputs + num_geometry, length)
    readable_inputs = slice(0, n_hist + num_inputs)
    allowed[inp, readable_inputs] = True
    allowed[geo, readable_inputs] = True
    allowed[act, readable_inputs] = True
    allowed[act, geo] = True
    idx = torch.arange(n_hist + num_inputs, length)
    allowed[idx, idx] = True  # each query reads itself
    allowed = allowed.expand(*batch_shape, length, length)
    if history_mask is not None and n_hist:
        real_tok = history_mask.repeat_interleave(tokens_per_frame, dim=-1)  # [*B, n_hist]
        col_ok = torch.cat(
            [real_tok, torch.ones(*real_tok.shape[:-1], length - n_hist, dtype=torch.bool)], dim=-1
        )
        allowed = allowed & col_ok.unsqueeze(-2)
        # a padded history token itself reads only itself, so its softmax row stays finite
        eye = torch.eye(length, dtype=torch.bool).expand_as(allowed)
        row_pad = ~torch.cat(
            [real_tok, torch.ones(*real_tok.shape[:-1], length - n_hist, dtype=torch.bool)], dim=-1
        )
        allowed = torch.where(row_pad.unsqueeze(-1), eye, allowed)
    return allowed


# GPT-2's "gelu_new" is the tanh-approximate GELU written as five Python-level ops; "gelu_pytorch_tanh"
# is the same function as one fused kernel (within 1e-6, tested). On 2 CPU cores it took a `small`
# training step from 330 to 308 ms (ad hoc; with fused AdamW: bench/train_throughput.py --side-by-side).
# Pretrained GPT-2 weights load unchanged.
_GELU = "gelu_pytorch_tanh"


class StemBackboneNet(nn.Module):
    """Tensor-level backbone: token groups in, ``(geometry_latents, action_latents)`` out."""

    def __init__(self, config: StemBackboneConfig) -> None:
        super().__init__()
        from transformers import GPT2Config, GPT2Model

        self.config = config
        if config.pretrained is not None:
            self.gpt2 = GPT2Model.from_pretrained(
                config.pretrained, attn_implementation=HF_ATTENTION, activation_function=_GELU
            )
            if self.gpt2.config.n_embd != config.hidden_size:
                raise ValueError(
                    f"StemBackbone: pretrained GPT-2 {config.pretrained!r} has n_embd="
                    f"{self.gpt2.config.n_embd}, the config asks hidden_size={config.hidden_size}"
                )
        else:
            gcfg = GPT2Config(
                n_embd=config.hidden_size,
                n_layer=config.num_layers,
                n_head=config.num_heads,
                n_positions=config.max_positions,
                vocab_size=1,  # inputs_embeds only: the token table is never read
                bos_token_id=None,
                eos_token_id=None,
                resid_pdrop=config.dropout,
                embd_pdrop=config.dropout,
                attn_pdrop=config.dropout,
                activation_function=_GELU,
            )
            gcfg._attn_implementation = HF_ATTENTION  # SDPA, matmuls when training on CPU
            self.gpt2 = GPT2Model(gcfg)
        self.gpt2.wte.weight.requires_grad_(False)
        d = config.hidden_size
        self.geometry_queries = nn.Parameter(torch.randn(config.num_geometry_queries, d) * 0.02)
        self.action_queries = nn.Parameter(torch.randn(config.num_action_queries, d) * 0.02)
        # one learned embedding per token group tells the GPT which modality a token carries
        self.type_embed = nn.Embedding(6, d)
        nn.init.normal_(self.type_embed.weight, std=0.02)
        self.input_norm = nn.LayerNorm(d)

    def forward(
        self,
        history: torch.Tensor | None,
        inputs: list[torch.Tensor],
        history_frames: int = 0,
        history_mask: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Run GPT-2. ``history`` ``[B, T*q, D]`` or None; ``inputs`` a list of ``[B, N_i, D]`` groups."""
        cfg = self.config
        batch = inputs[0].shape[0]
        groups: list[torch.Tensor] = []
        type_ids: list[int] = []
        if history is not None:
            groups.append(history)
            type_ids += [0] * history.shape[1]
        for i, group in enumerate(inputs, start=1):
            groups.append(group)
            type_ids += [min(i, 3)] * group.shape[1]
        n_inputs = sum(g.shape[1] for g in inputs)
        dtype = inputs[0].dtype
        groups.append(self.geometry_queries.to(dtype).expand(batch, -1, -1))
        groups.append(self.action_queries.to(dtype).expand(batch, -1, -1))
        type_ids += [4] * cfg.num_geometry_queries + [5] * cfg.num_action_queries
        x = torch.cat(groups, dim=1)
        x = self.input_norm(x + self.type_embed(torch.tensor(type_ids, device=x.device)).to(x.dtype))
        if x.shape[1] > self.gpt2.config.n_positions:
            raise StemVLAInputError(
                f"StemBackbone: sequence of {x.shape[1]} tokens exceeds max_positions="
                f"{self.gpt2.config.n_positions}; shorten the history or raise max_positions"
            )
        n_hist = 0 if history is None else history.shape[1]
        tokens_per_frame = n_hist // history_frames if history_frames else 0
        allowed = build_attention_mask(
            history_frames if history is not None else 0,
            tokens_per_frame,
            n_inputs,
            cfg.num_geometry_queries,
            cfg.num_action_queries,
            history_mask=history_mask if history is not None else None,
            batch_shape=(batch,),
        ).to(x.device)
        additive = torch.zeros(allowed.shape, dtype=x.dtype, device=x.device)
        additive = additive.masked_fill(~allowed, torch.finfo(x.dtype).min).unsqueeze(1)
        hidden = self.gpt2(inputs_embeds=x, attention_mask=additive).last_hidden_state
        n_geo, n_act = cfg.num_geometry_queries, cfg.num_action_queries
        geometry = hidden[:, -(n_geo + n_act) : -n_act]
        action = hidden[:, -n_act:]
        return geometry, action


class StemBackbone(TensorDictModuleBase):
    """TensorDict wrapper of :class:`StemBackboneNet` (see the module docstring for an example).

    Reads ``("tokens", *)`` groups (history optional) and writes ``("latent","geometry")`` and
    ``("latent","action")``.
    """

    def __init__(
        self,
        config: StemBackboneConfig,
        *,
        history_key: NestedKey | None = keys.TOKENS_HISTORY,
        history_mask_key: NestedKey = keys.HISTORY_MASK,
        input_keys: tuple[NestedKey, ...] = (keys.TOKENS_TEXT, keys.TOKENS_STATE, keys.TOKENS_IMAGE),
        out_keys: tuple[NestedKey, NestedKey] = (keys.LATENT_GEOMETRY, keys.LATENT_ACTION),
    ) -> None:
        super().__init__()
        self.net = StemBackboneNet(config)
        self.config = config
        self.history_key = history_key
        self.history_mask_key = history_mask_key
        self.input_keys = list(input_keys)
        self.in_keys = ([history_key] if history_key is not None else []) + self.input_keys
        self.out_keys = list(out_keys)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        d = self.config.hidden_size
        batch_shape = td.batch_size
        inputs = [
            check_tensor(td, k, trailing_shape=(None, d), floating=True, module="StemBackbone").reshape(
                -1, *td.get(k).shape[len(batch_shape) :]
            )
            for k in self.input_keys
        ]
        history = None
        frames = 0
        mask = None
        if self.history_key is not None:
            history = check_tensor(
                td, self.history_key, trailing_shape=(None, d), floating=True, module="StemBackbone"
            )
            history = history.reshape(-1, *history.shape[len(batch_shape) :])
            q = self.config.history_tokens_per_frame
            if history.shape[1] % q:
                raise StemVLAInputError(
                    f"StemBackbone: input {self.history_key!r} has {history.shape[1]} tokens, expected a "
                    f"multiple of history_tokens_per_frame={q}"
                )
            frames = history.shape[1] // q
            if self.history_mask_key in td.keys(include_nested=True):
                mask = td.get(self.history_mask_key)
                if mask.dtype != torch.bool or mask.shape[-1] != frames:
                    raise StemVLAInputError(
                        f"StemBackbone: input {self.history_mask_key!r} expected bool [..., {frames}], "
                        f"got {mask.dtype} {list(mask.shape)}"
                    )
                mask = mask.reshape(-1, frames)
        geometry, action = self.net(history, inputs, history_frames=frames, history_mask=mask)
        td.set(self.out_keys[0], geometry.reshape(*batch_shape, *geometry.shape[1:]))
        td.set(self.out_keys[1], action.reshape(*batch_shape, *action.shape[1:]))
        return td
