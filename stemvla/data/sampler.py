"""torchrl ``Sampler``s that draw frames uniformly from a subset (e.g. the training episodes).

Like torchrl's ``RandomSampler`` / ``SamplerWithoutReplacement`` pair, ``FrameSampler(...,
replacement=False)`` dispatches to :class:`FrameSamplerWithoutReplacement`.

Example:
    >>> import torch
    >>> from torchrl.data import LazyTensorStorage
    >>> storage = LazyTensorStorage(10)
    >>> storage.set(torch.arange(10), torch.zeros(10))
    >>> idx, _ = FrameSampler(torch.tensor([2, 3, 4]), seed=0).sample(storage, 5)
    >>> set(idx.tolist()) <= {2, 3, 4}
    True
    >>> s = FrameSampler(torch.tensor([2, 3, 4, 5]), seed=0, replacement=False)
    >>> sorted(torch.cat([s.sample(storage, 2)[0], s.sample(storage, 2)[0]]).tolist())
    [2, 3, 4, 5]
"""

from __future__ import annotations

from typing import Any

import torch
from torchrl.data.replay_buffers.samplers import Sampler
from torchrl.data.replay_buffers.samplers import base as _sampler_base


class FrameSampler(Sampler):
    """Uniform sampling with replacement of storage indices from ``indices`` (all frames when ``None``).

    ``seed`` makes the draws reproducible (a private ``torch.Generator``).
    """

    def __init__(self, indices: torch.Tensor | None = None, *, seed: int | None = None) -> None:
        self.indices = None if indices is None else torch.as_tensor(indices, dtype=torch.int64)
        self.generator = torch.Generator()
        self.generator.manual_seed(seed if seed is not None else int(torch.randint(0, 2**62, ()).item()))

    def _pool(self, storage: Any) -> torch.Tensor:
        pool = self.indices if self.indices is not None else torch.arange(len(storage))
        if len(pool) == 0:
            raise RuntimeError(f"{type(self).__name__}: no frames to sample from (empty split?)")
        return pool

    def sample(self, storage: Any, batch_size: int) -> tuple[torch.Tensor, dict]:
        pool = self._pool(storage)
        return pool[torch.randint(len(pool), (batch_size,), generator=self.generator)], {}

    def _empty(self) -> None:
        pass

    def dumps(self, path: Any) -> None:  # nothing on disk: the pool is rebuilt from the split
        ...

    def loads(self, path: Any) -> None: ...

    def state_dict(self) -> dict[str, Any]:
        return {"generator": self.generator.get_state()}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.generator.set_state(state_dict["generator"])


class FrameSamplerWithoutReplacement(FrameSampler):
    """Every frame of ``indices`` once per epoch, in a fresh random order; the last partial batch is dropped.

    :attr:`ran_out` is True after the batch that ends an epoch.
    """

    def __init__(self, indices: torch.Tensor | None = None, *, seed: int | None = None) -> None:
        super().__init__(indices, seed=seed)
        self._perm: torch.Tensor | None = None
        self._cursor = 0
        self._ran_out = False

    def sample(self, storage: Any, batch_size: int) -> tuple[torch.Tensor, dict]:
        pool = self._pool(storage)
        if batch_size > len(pool):
            raise RuntimeError(f"{type(self).__name__}: batch_size {batch_size} > {len(pool)} frames")
        if self._perm is None or self._cursor + batch_size > len(self._perm):
            self._perm = pool[torch.randperm(len(pool), generator=self.generator)]
            self._cursor = 0
        out = self._perm[self._cursor : self._cursor + batch_size]
        self._cursor += batch_size
        self._ran_out = self._cursor + batch_size > len(self._perm)
        return out, {}

    @property
    def ran_out(self) -> bool:
        return self._ran_out

    def _empty(self) -> None:
        self._perm, self._cursor, self._ran_out = None, 0, False

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "perm": self._perm, "cursor": self._cursor}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        super().load_state_dict(state_dict)
        self._perm, self._cursor = state_dict["perm"], state_dict["cursor"]


_sampler_base._REPLACEMENT_DISPATCH[FrameSampler] = FrameSamplerWithoutReplacement
