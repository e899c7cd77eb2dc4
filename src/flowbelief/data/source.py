"""What training reads its pairs from: ``TaskData`` in memory or ``BlockTaskData`` from a
file, block by block."""

from __future__ import annotations

__all__ = ["BatchSource"]

from typing import TYPE_CHECKING, Protocol, runtime_checkable

if TYPE_CHECKING:
    import numpy as np
    import torch

    from flowbelief.data.inputs import InputConfig
    from flowbelief.data.tasks import Batch, Standardizer, TaskConfig


@runtime_checkable
class BatchSource(Protocol):
    """The (context, target) pairs of a task, drawn batch by batch.

    Attributes:
        config: the task (resolved for the data).
        skipped: trajectories that gave no pair.
    """

    config: TaskConfig
    skipped: int

    def __len__(self) -> int:
        """The number of pairs ``P``."""
        ...

    @property
    def feature_dim(self) -> int:
        """``F``, the features per context point."""
        ...

    @property
    def target_dim(self) -> int:
        """``D``, the target's length."""
        ...

    @property
    def query_dim(self) -> int:
        """``Q``, the query's length (0: none)."""
        ...

    def batch(self, index: torch.Tensor | np.ndarray | None = None) -> Batch:
        """The pairs ``index`` as one padded ``Batch``."""
        ...

    def draw(self, batch_size: int, iteration: int, generator: torch.Generator,
             seed: int = 0) -> torch.Tensor:
        """``(batch_size,)`` the pairs of training step ``iteration`` (from ``generator``)."""
        ...

    def fit_standardizer(self, *, inputs: InputConfig | None = None) -> Standardizer:
        """The standardization fitted on these pairs and their trajectories (with
        ``inputs``: also the maps of the inputs a model derives)."""
        ...
