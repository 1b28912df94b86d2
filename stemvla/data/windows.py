"""History windows, action chunks and future targets gathered from a frame store by index arithmetic.

For a sampled frame ``t`` of an episode stored at global indices ``[s, e]``:

- history ``t-T+1 .. t``: indices clamped at ``s`` (the first frame repeats), mask True where real;
- chunk ``t .. t+n-1``: indices clamped at ``e``, ``ACTION_IS_PAD`` True past the end; padded actions
  repeat the last action (``pad_action="last"``, default) or are zeros (``pad_action="zero"``);
- future frame ``min(t + n_future, e)``.

Everything is a few tensor ops on ``[B, T]`` / ``[B, n]`` index grids and one ``index_select`` per
column; no Python loop per sample.

Example:
    >>> w = window_indices(torch.tensor([0, 5]), torch.tensor([0, 3]), torch.tensor([9, 6]),
    ...                    history=3, chunk=3, future=3)
    >>> w.history.tolist(), w.history_mask.tolist()
    ([[0, 0, 0], [3, 4, 5]], [[False, False, True], [True, True, True]])
    >>> w.chunk.tolist(), w.chunk_pad.tolist(), w.future.tolist()
    ([[0, 1, 2], [5, 6, 6]], [[False, False, False], [False, False, True]], [3, 6])
"""

from __future__ import annotations

from typing import Any, Literal, NamedTuple

import torch
from tensordict import NonTensorData, NonTensorStack, TensorDictBase
from torchrl.envs.transforms import Transform

from stemvla import keys
from stemvla.data.errors import data_error
from stemvla.data.feature_cache import instructions_fingerprint
from stemvla.data.store import FrameStore, index_rows


class WindowIndices(NamedTuple):
    history: torch.Tensor  # int64 [B, T]
    history_mask: torch.Tensor  # bool [B, T], True = real frame
    chunk: torch.Tensor  # int64 [B, n]
    chunk_pad: torch.Tensor  # bool [B, n], True = past the episode end
    future: torch.Tensor  # int64 [B]


def window_indices(
    t: torch.Tensor, start: torch.Tensor, end: torch.Tensor, *, history: int, chunk: int, future: int
) -> WindowIndices:
    """Global indices of the history, chunk and future frames of ``t`` (``start``/``end`` inclusive)."""
    t, start, end = t.unsqueeze(-1), start.unsqueeze(-1), end.unsqueeze(-1)
    hist = t + torch.arange(1 - history, 1, dtype=torch.int64)
    chunk_idx = t + torch.arange(chunk, dtype=torch.int64)
    return WindowIndices(
        history=torch.maximum(hist, start),
        history_mask=hist >= start,
        chunk=torch.minimum(chunk_idx, end),
        chunk_pad=chunk_idx > end,
        future=torch.minimum(t + future, end).squeeze(-1),
    )


class TemporalWindowTransform(Transform):
    """Replay-buffer transform: add history, chunk, future and cached features to sampled frames.

    The sampled rows must carry ``keys.EPISODE`` and ``keys.FRAME_INDEX`` (frame-store columns); the
    transform recovers each row's global index from them and gathers the rest from ``store``.

    Adds ``HISTORY_IMAGE [B,T,3,H,W]`` uint8, ``HISTORY_MASK [B,T]`` bool, ``ACTION_CHUNK [B,n,A]``,
    ``ACTION_IS_PAD [B,n]`` bool, ``TARGET_FUTURE_IMAGE [B,3,H,W]`` uint8, ``INSTRUCTION`` (a
    ``NonTensorStack`` of strings); with ``features`` (a ``[N,P,C]`` per-frame cache)
    ``HISTORY_GEOMETRY [B,T,P,C]`` and ``TARGET_FUTURE_GEOMETRY [B,P,C]``; with ``text_embeddings``
    (``[num_tasks, E]``) ``TEXT_EMBEDDING [B,E]``.

    Example:
        >>> # rb = TensorDictReplayBuffer(storage=store.storage, sampler=FrameSampler(...),
        >>> #                             transform=TemporalWindowTransform(store, history=4, chunk=8))
    """

    def __init__(
        self,
        store: FrameStore,
        *,
        history: int = 4,
        chunk: int = 8,
        future: int | None = None,
        pad_action: Literal["last", "zero"] = "last",
        features: Any = None,
        text_embeddings: Any = None,
        feature_dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        if history < 1 or chunk < 1:
            raise ValueError(
                f"TemporalWindowTransform: history and chunk must be >= 1, got {history}, {chunk}"
            )
        if pad_action not in ("last", "zero"):
            raise ValueError(
                f"TemporalWindowTransform: pad_action must be 'last' or 'zero', got {pad_action!r}"
            )
        self.store = store
        self.history, self.chunk = history, chunk
        self.future = chunk if future is None else future
        self.pad_action = pad_action
        self.feature_dtype = feature_dtype
        self._start = store.episode_offsets
        self._end = store.episode_offsets + store.episode_lengths - 1
        self._images = store.column(keys.IMAGE)
        self._actions = store.column(keys.ACTION)
        self._features = _checked_cache(features, store.num_frames, store.fingerprint, "features")
        self._instruction_leaves: dict[torch.device | None, list[NonTensorData]] = {}
        self._text = _checked_cache(
            text_embeddings,
            len(store.instructions),
            instructions_fingerprint(store.instructions),
            "text_embeddings",
        )

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        episode = tensordict.get(keys.EPISODE).reshape(-1)
        t = self._start[episode] + tensordict.get(keys.FRAME_INDEX).reshape(-1)
        w = window_indices(
            t,
            self._start[episode],
            self._end[episode],
            history=self.history,
            chunk=self.chunk,
            future=self.future,
        )
        tensordict.set(keys.HISTORY_IMAGE, index_rows(self._images, w.history))
        tensordict.set(keys.HISTORY_MASK, w.history_mask)
        chunk = index_rows(self._actions, w.chunk)
        if self.pad_action == "zero":
            chunk = chunk.masked_fill(w.chunk_pad.unsqueeze(-1), 0.0)
        tensordict.set(keys.ACTION_CHUNK, chunk)
        tensordict.set(keys.ACTION_IS_PAD, w.chunk_pad)
        tensordict.set(keys.TARGET_FUTURE_IMAGE, index_rows(self._images, w.future))
        task = tensordict.get(keys.TASK_ID).reshape(-1)
        tensordict.set(keys.INSTRUCTION, self._instructions(task, tensordict.device))
        if self._features is not None:
            tensordict.set(keys.HISTORY_GEOMETRY, self._cast(index_rows(self._features, w.history)))
            tensordict.set(keys.TARGET_FUTURE_GEOMETRY, self._cast(index_rows(self._features, w.future)))
        if self._text is not None:
            tensordict.set(keys.TEXT_EMBEDDING, self._cast(index_rows(self._text, task)))
        return tensordict

    _call = forward

    def _instructions(self, task: torch.Tensor, device: torch.device | None) -> NonTensorStack:
        """A ``NonTensorStack`` of the tasks' strings, stacked from one cached ``NonTensorData`` per task.

        Building (and moving to the batch's device) a fresh ``NonTensorData`` per sample cost about
        4 ms per batch of 64, a quarter of the whole sample; stacking cached leaves costs ~0.1 ms.
        """
        cached = self._instruction_leaves.get(device)
        if cached is None:
            cached = [NonTensorData(text, device=device) for text in self.store.instructions]
            self._instruction_leaves[device] = cached
        return NonTensorStack(*[cached[i] for i in task.tolist()], stack_dim=0)

    def _cast(self, x: torch.Tensor) -> torch.Tensor:
        return x if self.feature_dtype is None else x.to(self.feature_dtype)


def _checked_cache(cache: Any, rows: int, expected: str, name: str) -> torch.Tensor | None:
    """Accept a FeatureCache (its data fingerprint must be ``expected``) or a plain ``[rows, ...]`` tensor."""
    if cache is None:
        return None
    tensor = cache if isinstance(cache, torch.Tensor) else getattr(cache, "values", cache)
    fingerprint = getattr(cache, "data_fingerprint", None)
    if fingerprint is not None and fingerprint != expected:
        raise data_error(
            getattr(cache, "path", name),
            name,
            f"cache was computed for other data ({fingerprint[:12]}, not {expected[:12]})",
        )
    if not isinstance(tensor, torch.Tensor) or tensor.shape[0] != rows:
        shape = tuple(tensor.shape) if isinstance(tensor, torch.Tensor) else type(tensor).__name__
        raise data_error(getattr(cache, "path", name), name, f"expected {rows} rows, got {shape}")
    return tensor
