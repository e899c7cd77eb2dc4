"""Mixture density network (Bishop, 1994): a Gaussian mixture whose parameters are an MLP
of the context embedding.

Published: 5 components, two hidden layers of 8 tanh units (temporal task: the time as
input). Here it takes any conditioning network, so it also serves the history task.
Components have full covariances (Cholesky factors with a positive diagonal).

Options (``[model.options]``, ``MDNOptions``): ``components`` (5), ``hidden`` ([8, 8]).
"""

from __future__ import annotations

__all__ = ["MDNOptions", "MixtureDensityNetwork", "build_mdn", "load_mdn"]

from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import Tensor, nn
from torch.distributions import Categorical, MultivariateNormal

from flowbelief.data.tasks import Standardizer, TaskData
from flowbelief.data.trajectories import TrajectoryDataset
from flowbelief.evaluation.blocks import BoundedMixture
from flowbelief.models.base import LearnedEstimator, ModelConfig, ModelSpec
from flowbelief.schema import ConfigError, check_ranges, from_dict


@dataclass(frozen=True)
class MDNOptions:
    """The MDN's ``[model.options]``.

    Args:
        components: the mixture's components ``K`` (at least 1).
        hidden: the widths of the head's tanh layers (at least one layer, each at least 1).
    """

    components: int = 5
    hidden: tuple[int, ...] = (8, 8)
    RANGES: ClassVar[dict] = {"components": (1, None), "hidden": (1, None)}

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden", tuple(self.hidden))
        check_ranges(self, "model.options", {"components": self.RANGES["components"]})
        if not self.hidden or min(self.hidden) < 1:
            raise ConfigError(f"model.options.hidden must list one or more positive layer "
                              f"widths, got {list(self.hidden)}")


class MixtureDensityNetwork(LearnedEstimator):
    """``p(x | c) = sum_k pi_k(c) N(x; mu_k(c), Sigma_k(c))`` in physical units."""

    kind = "mdn"

    def __init__(self, config: ModelConfig, standardizer: Standardizer | None = None) -> None:
        super().__init__(config, standardizer)
        options = from_dict(MDNOptions, config.options, "model.options")
        self.components = options.components
        hidden = list(options.hidden)
        d = config.target_dim
        self.tril = torch.tril_indices(d, d)
        outputs = self.components * (1 + d + self.tril.shape[1])
        layers: list[nn.Module] = []
        width = self.head_dim
        for h in hidden:
            layers += [nn.Linear(width, h), nn.Tanh()]
            width = h
        layers.append(nn.Linear(width, outputs))
        self.head = nn.Sequential(*layers)

    def head_distribution(self, embedding: Tensor) -> BoundedMixture:
        """The belief over ``target - reference`` for the head part of a context vector."""
        b, d, k = embedding.shape[0], self.config.target_dim, self.components
        out = self.head(embedding)
        logits, loc, chol = out.split([k, k * d, k * self.tril.shape[1]], dim=-1)
        loc = loc.reshape(b, k, d)
        factor = torch.zeros(b, k, d, d, dtype=out.dtype, device=out.device)
        factor[..., self.tril[0], self.tril[1]] = chol.reshape(b, k, -1)
        diagonal = torch.nn.functional.softplus(factor.diagonal(dim1=-2, dim2=-1)) + 1e-4
        factor = factor.tril(-1) + torch.diag_embed(diagonal)
        # standardized -> physical: x = loc_t + scale_t * u
        scale = self.head_scale
        loc = self.head_loc + scale * loc
        factor = scale[:, None] * factor
        return BoundedMixture(Categorical(logits=logits),
                              MultivariateNormal(loc, scale_tril=factor))


def build_mdn(spec: ModelSpec, data: TaskData, standardizer: Standardizer,
              vehicle: dict | None = None, dataset: TrajectoryDataset | None = None
              ) -> MixtureDensityNetwork:
    """A fresh MDN of ``spec`` sized for the task ``data`` (the registry's builder)."""
    return MixtureDensityNetwork(ModelConfig.sized(spec, data), standardizer)


def load_mdn(checkpoint: dict, standardizer: Standardizer | None = None
             ) -> MixtureDensityNetwork:
    """The MDN saved as ``checkpoint`` (the registry's loader)."""
    return MixtureDensityNetwork.from_checkpoint(checkpoint)
