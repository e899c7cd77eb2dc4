"""The optimizer of ``fit``: Adam over one flat buffer of all trainable parameters."""

from __future__ import annotations

__all__ = ["FlatAdam", "adam"]

import torch
from torch import nn


class FlatAdam(torch.optim.Adam):
    """Adam (default betas) over all of a model's trainable parameters as one flat buffer.

    The parameters and their gradients become views into two contiguous tensors, so a step
    is one fused kernel over one tensor: the same element-wise algorithm as per-parameter
    Adam (tested), without its per-tensor cost (about 1.5 ms a step for the ~200 tensors of
    the published flow). Gradients are zeroed in place, never set to None, so the views
    stay valid; a parameter that gets no gradient in a step takes a zero one (per-parameter
    Adam would skip it). Make it after moving the model to its device.
    """

    def __init__(self, model: nn.Module, lr: float) -> None:
        params = [p for p in model.parameters() if p.requires_grad]
        self.sizes = [p.numel() for p in params]
        flat = torch.cat([p.detach().reshape(-1) for p in params]) if params \
            else torch.zeros(0)
        grad = torch.zeros_like(flat)
        offset = 0
        with torch.no_grad():
            for p, n in zip(params, self.sizes, strict=True):
                p.set_(flat.untyped_storage(), offset, p.shape)
                p.grad = grad[offset:offset + n].view(p.shape)
                offset += n
        self.flat = nn.Parameter(flat)
        self.flat.grad = grad
        super().__init__([self.flat], lr=lr, fused=True)

    def zero_grad(self, set_to_none: bool = True) -> None:
        """Zero every gradient in place (``set_to_none`` is ignored: see the class)."""
        self.flat.grad.zero_()


def adam(model: nn.Module, lr: float) -> FlatAdam:
    """The optimizer of ``fit``: ``FlatAdam`` (Adam, default betas, one fused step)."""
    return FlatAdam(model, lr)
