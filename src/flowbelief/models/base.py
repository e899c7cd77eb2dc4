"""The belief model: standardizer + conditioning network + conditional flow.

``BeliefModel(context, lengths, query)`` returns a ``NormalizingFlow`` distribution over the
target in *physical* units: standardization is an affine bijection inside the model, so the
standardized log-likelihood the paper reports is a conversion
(``standardized = physical + sum(log target_scale)``), not a different model.
"""

from __future__ import annotations

__all__ = [
    "BeliefModel",
    "ConditionalEstimator",
    "InputError",
    "ModelConfig",
    "check_context",
    "standardized_steps",
]

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial

import numpy as np
import torch
from torch import Tensor, nn
from torch.distributions import AffineTransform, Distribution, TransformedDistribution
from zuko.distributions import NormalizingFlow
from zuko.transforms import ComposedTransform

from flowbelief.belief import Belief
from flowbelief.belief_sources import ModelSource
from flowbelief.data.inputs import InputConfig, Shift, last_point, reference_of, step_deltas
from flowbelief.data.tasks import Batch, Standardizer
from flowbelief.models.conditioners import (
    ConditionerConfig,
    RecurrentConditioner,
    build_conditioner,
)
from flowbelief.models.flows import FlowConfig, build_flow
from flowbelief.models.fused import CompiledFlow, PackedFlow, fusable
from flowbelief.validation import InputError, RangeCheck, check_range

MODEL_FORMAT_VERSION = 1


@dataclass(frozen=True)
class ModelConfig:
    """Everything needed to rebuild a model: sizes of its data and its architecture."""

    features: int
    target_dim: int
    query_dim: int = 0
    conditioner: ConditionerConfig = field(default_factory=ConditionerConfig)
    flow: FlowConfig = field(default_factory=FlowConfig)
    options: dict = field(default_factory=dict)
    inputs: InputConfig = field(default_factory=InputConfig.published)
    reference: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "reference", tuple(int(c) for c in self.reference))
        if self.reference and len(self.reference) != self.target_dim:
            raise ValueError(f"reference names {len(self.reference)} columns for a "
                             f"{self.target_dim}-dimensional target")
        if any(c >= self.features for c in self.reference):
            raise ValueError(f"reference columns {self.reference} beyond the context's "
                             f"{self.features} features")

    def to_dict(self) -> dict:
        """Plain data (TOML- and JSON-ready) that ``from_dict`` reads back."""
        return {"features": self.features, "target_dim": self.target_dim,
                "query_dim": self.query_dim, "conditioner": self.conditioner.to_dict(),
                "flow": self.flow.to_dict(), "options": dict(self.options),
                "inputs": self.inputs.to_dict(), "reference": list(self.reference)}

    @classmethod
    def from_dict(cls, values: dict) -> ModelConfig:
        """The inverse of ``to_dict`` (checked)."""
        values = dict(values)
        unknown = set(values) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"unknown model options: {sorted(unknown)}")
        return cls(
            features=int(values["features"]), target_dim=int(values["target_dim"]),
            query_dim=int(values.get("query_dim", 0)),
            conditioner=ConditionerConfig.from_dict(values.get("conditioner", {})),
            flow=FlowConfig.from_dict(values.get("flow", {})),
            options=dict(values.get("options", {})),
            inputs=InputConfig.from_dict(values.get("inputs", InputConfig.published().to_dict())),
            reference=tuple(values.get("reference", ())),
        )


def check_context(
    context: Tensor, lengths: Tensor, features: int, query: Tensor | None = None,
    query_dim: int = 0, time_column: int | None = -1,
) -> None:
    """Validate a padded context batch; raise ``InputError`` naming the problem.

    Checks the shapes (``context [B, T, F]``, ``lengths [B]``, ``query [B, Q]``), that
    ``1 <= lengths <= T``, that valid entries are finite, and that times (the last feature)
    strictly increase within each history.
    """
    if context.ndim != 3:
        raise InputError(f"context must have shape [B, T, F], got {tuple(context.shape)}")
    b, t, f = context.shape
    if f != features:
        raise InputError(f"context has {f} features per step, the model expects {features}")
    if lengths.shape != (b,):
        raise InputError(f"lengths must have shape [{b}], got {tuple(lengths.shape)}")
    if context.is_meta or lengths.is_meta:  # shapes only: a meta tensor holds no values
        _check_query_shape(query, b, query_dim)
        return
    if b and (lengths.min() < 1):
        raise InputError("every history needs at least one point (got an empty history)")
    if b and lengths.max() > t:
        raise InputError(f"a length ({int(lengths.max())}) exceeds the context's {t} steps")
    valid = torch.arange(t, device=lengths.device)[None] < lengths[:, None]
    if not torch.isfinite(context[valid]).all():
        raise InputError("context contains NaN or infinite values")
    if time_column is not None and t > 1:
        times = context[..., time_column]
        step_ok = (times[:, 1:] > times[:, :-1]) | ~valid[:, 1:]
        if not step_ok.all():
            row = int((~step_ok).any(1).nonzero()[0])
            raise InputError(f"times must strictly increase within a history (history {row} "
                             "has repeated or decreasing times)")
    _check_query_shape(query, b, query_dim)
    if query_dim and not torch.isfinite(query).all():
        raise InputError("query contains NaN or infinite values")


def _check_query_shape(query: Tensor | None, b: int, query_dim: int) -> None:
    if query_dim:
        if query is None or query.shape != (b, query_dim):
            shape = None if query is None else tuple(query.shape)
            raise InputError(f"this model needs a query of shape [{b}, {query_dim}] "
                             f"(e.g. the target time), got {shape}")
    elif query is not None:
        raise InputError("this model takes no query (it was trained without a target time)")


def standardized_steps(points: Tensor, deltas: Tensor, first: Tensor, loc: Tensor,
                       scale: Tensor, delta_standardization: tuple[Tensor, Tensor] | None
                       ) -> Tensor:
    """A recurrent network's input for raw ``points [..., F]``: ``(points - loc) / scale``
    and, with ``delta_standardization`` (``(loc, scale)`` of the steps), the standardized
    ``deltas [..., F]`` to the step before, zero where ``first``."""
    scaled = (points - loc) / scale
    if delta_standardization is not None:
        delta_loc, delta_scale = delta_standardization
        steps = (deltas - delta_loc) / delta_scale
        scaled = torch.cat([scaled, steps * ~first[..., None]], -1)
    return scaled


class ConditionalEstimator(nn.Module):
    """Base of the learned estimators: standardization + conditioning network + a head.

    Subclasses set ``kind`` and implement ``head_distribution(embedding)``; everything else
    (embedding raw contexts, the estimator contract of ``flowbelief.contract``: predictions,
    the training loss, the streaming step; beliefs, checkpoints) is shared.

    Args:
        config: sizes and architecture.
        standardizer: fitted on the training data (identity if omitted).
    """

    kind = "base"
    exact_log_prob = True
    compilable = False  # whether ``compiled_distribution`` serves this model

    def __init__(self, config: ModelConfig, standardizer: Standardizer | None = None) -> None:
        super().__init__()
        self.config = config
        if standardizer is None:
            standardizer = Standardizer(
                np.zeros(config.target_dim), np.ones(config.target_dim),
                np.zeros(config.features), np.ones(config.features),
                np.zeros(config.query_dim), np.ones(config.query_dim))
        for name, value in dataclasses.asdict(standardizer).items():
            self.register_buffer(name, torch.as_tensor(np.asarray(value), dtype=torch.float32))
        self.inputs = config.inputs
        self.uses_reference = config.inputs.reference == "last" and \
            any(c >= 0 for c in config.reference)
        width = config.features * (2 if config.inputs.deltas else 1)
        self.conditioner = build_conditioner(config.conditioner, width)
        self.head_dim = self.conditioner.embedding_dim + config.query_dim
        self.context_dim = self.head_dim + (config.target_dim if self.uses_reference else 0)

    def options(self, defaults: dict) -> dict:
        """``config.options`` over ``defaults``; unknown option names raise ``ValueError``."""
        unknown = set(self.config.options) - set(defaults)
        if unknown:
            raise ValueError(f"unknown {self.kind} options {sorted(unknown)}; known: "
                             f"{sorted(defaults)}")
        return {**defaults, **self.config.options}

    @property
    def standardizer(self) -> Standardizer:
        """The standardization inside the model (float64)."""
        return Standardizer(**{f.name: getattr(self, f.name).double().cpu().numpy()
                               for f in dataclasses.fields(Standardizer)})

    def step_features(self, points: Tensor, deltas: Tensor, valid: Tensor,
                      first: Tensor) -> Tensor:
        """The network's standardized input for raw ``points [..., F]``.

        The points, and with ``inputs.deltas`` their ``deltas [..., F]`` to the step before
        (``first``: no step before); zero where not ``valid``.
        """
        delta_standardization = (self.delta_loc, self.delta_scale) if self.inputs.deltas \
            else None
        return standardized_steps(points, deltas, first, self.context_loc,
                                  self.context_scale, delta_standardization) * valid[..., None]

    def query_features(self, query: Tensor, last: Tensor) -> Tensor:
        """``[B, Q]``: the standardized query for the last context points ``last [B, F]``.

        With ``inputs.time = "relative"`` it is the time ahead of the last observation.
        """
        if self.inputs.time == "relative":
            return (query - last[:, -1:] - self.ahead_loc) / self.ahead_scale
        return (query - self.query_loc) / self.query_scale

    def embed(self, context: Tensor, lengths: Tensor, query: Tensor | None = None,
              sequence: Tensor | None = None) -> Tensor:
        """``[B, context_dim]``: the context vector ``distribution`` takes, for raw (physical)
        inputs (``sequence``: which rows nest as prefixes, see ``tasks.Batch``).

        It holds the conditioner's embedding ``[B, E]``, the standardized query ``[B, Q]``
        and, where the target is modelled relative to a reference, that reference
        ``[B, D]`` (physical units).
        """
        return self.context_vector(self.embed_history(context, lengths, sequence), query,
                                   last_point(context, lengths))

    def embed_history(self, context: Tensor, lengths: Tensor,
                      sequence: Tensor | None = None) -> Tensor:
        """``[B, E]``: the conditioner's embedding of raw (physical) contexts ``[B, T, F]``."""
        steps = torch.arange(context.shape[1], device=context.device)
        valid = steps[None] < lengths[:, None]
        deltas = step_deltas(context, lengths) if self.inputs.deltas else context
        scaled = self.step_features(context, deltas, valid,
                                    (steps == 0)[None].expand_as(valid))
        if sequence is None:
            return self.conditioner(scaled, lengths)
        return self.conditioner.forward_prefixes(scaled, lengths, sequence)

    def context_vector(self, embedding: Tensor, query: Tensor | None, last: Tensor
                        ) -> Tensor:
        """``[B, context_dim]`` from the embedding ``[B, E]``, the query ``[B, Q]`` and the
        histories' last points ``[B, F]``."""
        parts = [embedding]
        if query is not None:
            parts.append(self.query_features(query, last))
        if self.uses_reference:
            parts.append(reference_of(last, self.config.reference))
        return torch.cat(parts, -1) if len(parts) > 1 else embedding

    def split(self, vector: Tensor) -> tuple[Tensor, Tensor | None]:
        """A context vector's head part ``[B, E + Q]`` and reference ``[B, D]`` (or None)."""
        if not self.uses_reference:
            return vector, None
        return vector[..., :self.head_dim], vector[..., self.head_dim:]

    @property
    def recurrent(self) -> bool:
        """Whether ``step`` applies: the conditioner carries a recurrent state."""
        return isinstance(self.conditioner, RecurrentConditioner)

    def step(self, point: Tensor, state: tuple[object, Tensor] | None = None,
             at: Tensor | None = None) -> tuple[Tensor, tuple[object, Tensor]]:
        """One more point of a streamed history (recurrent conditioners only).

        Args:
            point: ``[1, F]`` the point's features (physical units, its time last).
            state: from the previous ``step`` (None at the start of a history).
            at: ``[1, Q]`` the target time, for models trained with one.

        Returns:
            The context vector ``[1, context_dim]`` (for ``distribution``) and the new
            state (``state`` itself is left as it was).

        Raises:
            InputError: a time not after the previous point's, values far outside the
                training data, or a missing, unexpected or too early ``at``.
        """
        hidden, previous = (None, None) if state is None else state
        t = float(point[0, -1])
        if previous is not None and t <= float(previous[0, -1]):
            raise InputError(f"times must strictly increase: got t = {t} after "
                             f"t = {float(previous[0, -1])}")
        if self.config.query_dim:
            if at is None:
                raise InputError("this model predicts at a given later time: pass at=T > t")
            if float(at.reshape(-1)[0]) <= t:
                raise InputError(f"at={float(at.reshape(-1)[0])} must be later than the "
                                 f"observation's t = {t}")
        elif at is not None:
            raise InputError("this model was trained without a target time: drop at=")
        first = torch.tensor([previous is None], device=point.device)
        if hidden is None:
            hidden = self.conditioner.zero_state(1, point)
        if at is not None:
            check_range(at, self.query_loc, self.query_scale, "at (the target time)")
        embedding, hidden = self.step_batch(point, hidden, point if previous is None
                                            else previous, first)
        return self.context_vector(embedding, at, point), (hidden, point)

    def step_batch(self, point: Tensor, hidden: object, previous: Tensor, first: Tensor
                   ) -> tuple[Tensor, object]:
        """One more point for each of ``K`` streamed histories, unchecked (the streaming
        filter checks times first; values far out are refused here). ``context_vector``
        of the result and the points gives what ``distribution`` takes.

        Args:
            point: ``[K, F]`` the new points (physical units, time last).
            hidden: the conditioner's state for the K histories (``zero_state`` at the start).
            previous: ``[K, F]`` each history's previous point (anything where ``first``).
            first: ``[K]`` booleans: the point is its history's first.

        Returns:
            The embeddings ``[K, E]`` and the new state (the inputs are left as they were).
        """
        check_range(point, self.context_loc, self.context_scale, "the observation")
        deltas = point - torch.where(first[:, None], point, previous)
        scaled = self.step_features(point, deltas, first.new_ones(()), first)
        return self.conditioner.step(scaled, hidden)

    def frozen_step(self) -> Callable[[Tensor, object, Tensor, Tensor], tuple[Tensor, object]]:
        """``step_batch`` with the weights and standardization as they are now, prepared
        once (see ``frozen_distribution``): for a streaming filter, which steps the same
        net at every update, without gradients. The same numbers and the same refusals of
        values far out; it does not see later changes to the weights."""
        check = RangeCheck(self.context_loc, self.context_scale, "the observation")
        loc, scale = self.context_loc.detach().clone(), self.context_scale.detach().clone()
        deltas = self.inputs.deltas
        delta_standardization = (self.delta_loc.detach().clone(),
                                 self.delta_scale.detach().clone()) if deltas else None
        step = self.conditioner.step
        if self.recurrent:
            with torch.no_grad():
                step = self.conditioner.frozen_step(loc.new_zeros(1, len(loc) * (1 + deltas)))

        def step_batch(point: Tensor, hidden: object, previous: Tensor, first: Tensor
                       ) -> tuple[Tensor, object]:
            check(point)
            steps = point - torch.where(first[:, None], point, previous)
            # step_features without its mask: every streamed point is valid
            return step(standardized_steps(point, steps, first, loc, scale,
                                           delta_standardization), hidden)

        return step_batch

    def head_distribution(self, embedding: Tensor) -> Distribution:  # pragma: no cover
        """The head's belief over ``target - reference`` (physical units; the target itself
        without a reference) for the head part ``[B, E + Q]`` of a context vector."""
        raise NotImplementedError

    def distribution(self, vector: Tensor) -> Distribution:
        """The belief (physical units) for a context vector from ``embed``; batch ``[B]``."""
        embedding, reference = self.split(vector)
        return self.shifted(self.head_distribution(embedding), reference)

    def shifted(self, dist: Distribution, reference: Tensor | None) -> Distribution:
        """``dist`` moved by ``reference [B, D]`` (an exact shift; None: unchanged)."""
        if reference is None:
            return dist
        if isinstance(dist, NormalizingFlow):
            return NormalizingFlow(ComposedTransform(Shift(-reference), dist.transform),
                                   dist.base)
        return TransformedDistribution(dist, Shift(reference))

    def frozen_distribution(self) -> Callable[[Tensor], Distribution]:
        """``distribution`` with the weights as they are now, prepared once: for serving many
        beliefs (e.g. a streaming filter); it does not see later changes to the weights."""
        return self.serving(self.frozen_head())

    def frozen_head(self) -> Callable[[Tensor], Distribution]:
        """``head_distribution`` prepared once (see ``frozen_distribution``)."""
        return self.head_distribution

    def serving(self, head: Callable[[Tensor], Distribution]) -> Callable[[Tensor], Distribution]:
        """``context vector -> belief`` from a ``head`` that takes the head part."""
        def distribution(vector: Tensor) -> Distribution:
            embedding, reference = self.split(vector)
            return self.shifted(head(embedding), reference)

        return distribution

    def compiled_distribution(self, samples: int = 100
                              ) -> Callable[[Tensor], Distribution]:
        """``frozen_distribution`` served through ``torch.compile`` (where ``compilable``).

        Raises:
            InputError: the model is not one that compiles.
        """
        raise InputError(f"a {self.kind!r} model is not served compiled")

    def forward(self, context: Tensor, lengths: Tensor, query: Tensor | None = None
                ) -> Distribution:
        """``p(target | context)`` in physical units, batch shape ``[B]``."""
        return self.distribution(self.embed(context, lengths, query))

    def predict(self, batch: Batch) -> Distribution:
        """The estimator contract: a ``Batch`` to its beliefs (batch ``[B]``, physical units)."""
        return self.distribution(self.embed(batch.context, batch.lengths, batch.query,
                                            batch.sequence))

    def training_loss(self, batch: Batch) -> Tensor:
        """The scalar loss ``fit`` minimizes: the mean negative log-likelihood (nats)."""
        return -self.predict(batch).log_prob(batch.target).mean()

    def log_prob(self, context: Tensor, lengths: Tensor, query: Tensor | None,
                 target: Tensor) -> Tensor:
        """``[B]`` log-density (nats, physical units) of ``target [B, D]``."""
        return self(context, lengths, query).log_prob(target)

    def standardized_offset(self) -> float:
        """Add to a physical log-density to get the standardized one: ``sum(log scale)``."""
        return float(self.target_scale.log().sum())

    def belief(self, context: Tensor, lengths: Tensor, query: Tensor | None = None,
               single: bool = False, samples: int = 4096, seed: int = 0) -> Belief:
        """A validated ``Belief`` (batch ``[B]``, or ``[]`` with ``single``) for a batch of
        raw contexts ``context [B, T, F]``, ``lengths [B]`` (the context is embedded once,
        in evaluation mode). Gradients reach the model's parameters and ``context`` (where
        it requires them) through ``log_prob`` and ``rsample``.

        Raises:
            InputError: wrong shapes, NaN or infinite values, empty histories, times that do
                not increase, values far outside the training data, or a missing or
                unexpected query.
        """
        time_column = -1 if self.config.features > 1 else None
        with torch.no_grad():
            check_context(context, lengths, self.config.features, query,
                          self.config.query_dim, time_column)
            if not context.is_meta:  # a meta tensor has shapes, no values
                valid = torch.arange(context.shape[1], device=lengths.device)[None] < \
                    lengths[:, None]
                check_range(context[valid], self.context_loc, self.context_scale,
                            "the context")
            if query is not None:
                check_range(query, self.query_loc, self.query_scale,
                            "the query (target time)")
        was_training = self.training
        self.eval()
        try:
            vector = self.embed(context, lengths, query)
        finally:
            self.train(was_training)
        return Belief(ModelSource(self, vector), single=single, samples=samples, seed=seed)

    # --- persistence --------------------------------------------------------------------
    def checkpoint(self) -> dict:
        """Plain data (config, tensors) that ``from_checkpoint`` rebuilds the model from."""
        return {"format": "flowbelief-model", "kind": self.kind, "version": MODEL_FORMAT_VERSION,
                "config": self.config.to_dict(), "state_dict": self.state_dict()}

    @classmethod
    def from_checkpoint(cls, data: dict) -> ConditionalEstimator:
        """Rebuild a model from ``checkpoint()`` output (no code is executed)."""
        if not isinstance(data, dict) or data.get("format") != "flowbelief-model":
            raise ValueError("not a flowbelief model checkpoint")
        if data.get("kind", "flow") != cls.kind:
            raise ValueError(f"a {data.get('kind')!r} checkpoint, not {cls.kind!r}")
        if data.get("version") != MODEL_FORMAT_VERSION:
            raise ValueError(f"model format version {data.get('version')}; this flowbelief "
                             f"reads version {MODEL_FORMAT_VERSION}")
        model = cls(ModelConfig.from_dict(data["config"]))
        dtypes = {v.dtype for v in data["state_dict"].values() if v.is_floating_point()}
        if dtypes == {torch.float64}:
            model = model.double()
        model.load_state_dict(data["state_dict"])
        return model


class BeliefModel(ConditionalEstimator):
    """Conditional normalizing flow ``p(target | context)`` with standardization inside.

    The flow's parameters live in zuko modules (``self.flow``). The paper's affine flow is
    evaluated by ``flowbelief.models.fused`` (the same function in far fewer tensor operations)
    while ``fused`` is true, its default where the flow has that form; set it to False
    to evaluate the zuko blocks one by one.
    """

    kind = "flow"

    def __init__(self, config: ModelConfig, standardizer: Standardizer | None = None) -> None:
        super().__init__(config, standardizer)
        self.flow = build_flow(config.flow, config.target_dim, self.head_dim)
        self.fused = fusable(self.flow)

    @property
    def compilable(self) -> bool:
        """The fused affine flow compiles (``compiled_distribution``)."""
        return self.fused

    def compiled_distribution(self, samples: int = 100
                              ) -> Callable[[Tensor], Distribution]:
        """The flow's ``log_prob`` and sampling compiled by ``torch.compile``, now (for one
        context vector and ``samples`` draws), not at the first use (a reference shift, where
        the model has one, stays outside the compiled programs).

        Raises:
            InputError: the flow is not the fused affine family.
            RuntimeError: torch.compile does not work here (no C++ compiler).
        """
        if not self.compilable:
            raise InputError("only the affine ('maf') flow is served compiled")
        with torch.no_grad():
            programs = CompiledFlow(self.packed())
        try:
            programs.warm_up(torch.zeros(1, self.head_dim), samples=samples)
        except Exception as error:  # torch.compile's failures come in many types
            raise RuntimeError(
                f"compile=True: torch.compile failed ({type(error).__name__}: {error}). It "
                "needs a working C++ compiler for its CPU backend; use compile=False to "
                "serve uncompiled") from error
        return self.serving(programs.distribution)

    def packed(self) -> PackedFlow:
        """The flow's parameters packed for ``distribution`` (pack once to serve many)."""
        return PackedFlow.pack(self.flow, self.head_loc, self.head_scale)

    def frozen_head(self) -> Callable[[Tensor], NormalizingFlow]:
        """The flow with its parameters packed once (see the base class)."""
        if not self.fused:
            return self.head_distribution
        with torch.no_grad():
            packed = self.packed()
        return partial(self.head_distribution, packed=packed)

    def head_distribution(self, embedding: Tensor, packed: PackedFlow | None = None
                          ) -> NormalizingFlow:
        """The flow for the head part of a context vector, in physical units; batch ``[B]``.

        Args:
            embedding: ``[B, E + Q]``.
            packed: parameters from ``packed()`` (by default packed anew, which keeps
                gradients flowing); only used while ``fused``.
        """
        if self.fused:
            packed = self.packed() if packed is None else packed
            return packed.distribution(embedding)
        standardized = self.flow(embedding)
        to_standard = AffineTransform(-self.head_loc / self.head_scale,
                                      1.0 / self.head_scale, event_dim=1)
        return NormalizingFlow(ComposedTransform(to_standard, standardized.transform),
                               standardized.base)
