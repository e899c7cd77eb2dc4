"""The learned estimators' base: standardizer + conditioning network + a head, and the
conditional flow.

``FlowModel(context, lengths, query)`` returns a ``NormalizingFlow`` distribution over the
target in *physical* units: standardization is an affine bijection inside the model, so the
standardized log-likelihood the paper reports is a conversion
(``standardized = physical + sum(log target_scale)``), not a different model.

``ModelSpec`` is a run file's ``[model]`` table (which estimator, its architecture, its
options); ``ModelConfig`` is a spec sized for its task data (what a checkpoint holds).
"""

from __future__ import annotations

__all__ = [
    "FlowModel",
    "LearnedEstimator",
    "FlowOptions",
    "InputError",
    "ModelConfig",
    "ModelSpec",
    "build_flow",
    "load_flow",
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

from flowbelief import registry
from flowbelief.angles import checked_dims
from flowbelief.belief import Belief
from flowbelief.belief_sources import ModelSource
from flowbelief.contract import InputSpec, StepBatch
from flowbelief.data.inputs import (
    InputConfig,
    Shift,
    last_point,
    reference_columns,
    reference_of,
    step_deltas,
)
from flowbelief.data.tasks import Batch, Standardizer, TaskData
from flowbelief.data.trajectories import TrajectoryDataset
from flowbelief.models import circular
from flowbelief.models.conditioners import (
    ConditionerConfig,
    RecurrentConditioner,
    build_conditioner,
)
from flowbelief.models.flows import FlowConfig
from flowbelief.models.fused import CompiledFlow, PackedFlow, fusable
from flowbelief.validation import InputError, RangeCheck, check_range

MODEL_FORMAT_VERSION = 1


@dataclass(frozen=True)
class ModelSpec:
    """Which estimator, and its architecture: a run file's ``[model]`` table.

    Args:
        kind: ``flow`` or another kind of ``flowbelief.registry``.
        conditioner: the conditioning network (learned kinds).
        flow: the flow (``kind = "flow"`` or ``"gap-flow"``).
        options: the kind's own options (``[model.options]``), checked against its options
            dataclass (``registry.Kind.read_options``): a wrong key or type is a
            ``ConfigError`` naming it (``model.options.components``).
        inputs: what a learned model derives from the raw context (``flowbelief.data.inputs``;
            ``InputConfig.published()`` for the paper's models).
    """

    kind: str = "flow"
    conditioner: ConditionerConfig = field(default_factory=ConditionerConfig)
    flow: FlowConfig = field(default_factory=FlowConfig)
    options: dict = field(default_factory=dict)
    inputs: InputConfig = field(default_factory=InputConfig)

    def __post_init__(self) -> None:
        # a ConfigError naming the known kinds, or the option that is wrong
        registry.kind(self.kind).read_options(self.options)


@dataclass(frozen=True)
class ModelConfig:
    """Everything needed to rebuild a learned model: the sizes of its data (features ``F``,
    target ``D``, query ``Q``, the target's reference columns, its circular dimensions) and
    its architecture (a ``ModelSpec``'s, see ``sized``).

    ``circular``: the target dimensions that are angles (``TaskData.circular``); a flow is
    then one over ``R^k x (S^1)^m`` (``flowbelief.models.circular``). They have no reference
    column.
    """

    features: int
    target_dim: int
    query_dim: int = 0
    conditioner: ConditionerConfig = field(default_factory=ConditionerConfig)
    flow: FlowConfig = field(default_factory=FlowConfig)
    options: dict = field(default_factory=dict)
    inputs: InputConfig = field(default_factory=InputConfig.published)
    reference: tuple[int, ...] = ()
    circular: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "reference", tuple(int(c) for c in self.reference))
        object.__setattr__(self, "circular", checked_dims(self.circular, self.target_dim))
        if any(self.reference[c] >= 0 for c in self.circular if self.reference):
            raise ValueError(f"circular dimensions {list(self.circular)} cannot have a "
                             f"reference column (reference {list(self.reference)})")
        if self.reference and len(self.reference) != self.target_dim:
            raise ValueError(f"reference names {len(self.reference)} columns for a "
                             f"{self.target_dim}-dimensional target")
        if any(c >= self.features for c in self.reference):
            raise ValueError(f"reference columns {self.reference} beyond the context's "
                             f"{self.features} features")

    @classmethod
    def sized(cls, spec: ModelSpec, data: TaskData) -> ModelConfig:
        """``spec``'s architecture sized for the task ``data``: its feature, target and query
        sizes and circular dimensions; for an observation sequence, ``spec.inputs`` and the
        target's reference columns (the published inputs for the temporal task's time)."""
        sequence = data.config.sequence
        return cls(data.feature_dim, data.target_dim, data.query_dim, spec.conditioner,
                   spec.flow, dict(spec.options),
                   inputs=spec.inputs if sequence else InputConfig.published(),
                   reference=reference_columns(data.config.target_columns,
                                               data.feature_names[:data.observation_dim],
                                               data.circular)
                   if sequence else (), circular=data.circular)

    def to_dict(self) -> dict:
        """Plain data (TOML- and JSON-ready) that ``from_dict`` reads back (``circular``
        only where there are some: checkpoints without them as before)."""
        values = {"features": self.features, "target_dim": self.target_dim,
                  "query_dim": self.query_dim, "conditioner": self.conditioner.to_dict(),
                  "flow": self.flow.to_dict(), "options": dict(self.options),
                  "inputs": self.inputs.to_dict(), "reference": list(self.reference)}
        if self.circular:
            values["circular"] = list(self.circular)
        return values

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
            flow=FlowConfig.from_dict(_saved_flow(values.get("flow", {}))),
            options=dict(values.get("options", {})),
            inputs=InputConfig.from_dict(values.get("inputs", InputConfig.published().to_dict())),
            reference=tuple(values.get("reference", ())),
            circular=tuple(values.get("circular", ())),
        )


def _saved_flow(values: dict) -> dict:
    """A saved model's flow options: one saved before MADE inputs were bounded has none
    (``made_input_bound = 0``), whatever the default for new models."""
    return {"made_input_bound": 0.0, **values}


def standardized_steps(points: Tensor, deltas: Tensor, first: Tensor, loc: Tensor,
                       scale: Tensor, delta_standardization: tuple[Tensor, Tensor] | None,
                       absolute: bool = True) -> Tensor:
    """A recurrent network's input for raw ``points [..., F]``: ``(points - loc) / scale``
    and, with ``delta_standardization`` (``(loc, scale)`` of the steps), the standardized
    ``deltas [..., F]`` to the step before, zero where ``first`` (without ``absolute``:
    those deltas alone)."""
    if delta_standardization is None:
        return (points - loc) / scale
    delta_loc, delta_scale = delta_standardization
    steps = (deltas - delta_loc) / delta_scale * ~first[..., None]
    return torch.cat([(points - loc) / scale, steps], -1) if absolute else steps


class LearnedEstimator(nn.Module):
    """Base of the learned estimators: standardization + conditioning network + a head.

    Subclasses set ``kind`` and implement ``head_distribution(embedding)``; everything else
    is shared: the estimator contract of ``flowbelief.contract`` (``predict``, ``belief``,
    ``checkpoint``, the training loss, the streaming step), embedding raw contexts into
    context vectors (``embed``) and their beliefs (``distribution``).

    Args:
        config: sizes and architecture.
        standardizer: fitted on the training data (identity if omitted).
    """

    kind = "base"
    exact_log_prob = True
    learned = True
    compilable = False  # whether ``compiled_distribution`` serves this model

    def __init__(self, config: ModelConfig, standardizer: Standardizer | None = None) -> None:
        super().__init__()
        self.config = config
        if standardizer is None:
            standardizer = Standardizer(
                np.zeros(config.target_dim), np.ones(config.target_dim),
                np.zeros(config.features), np.ones(config.features),
                np.zeros(config.query_dim), np.ones(config.query_dim),
                circular=config.circular)
        if standardizer.circular != config.circular:
            raise ValueError(f"the standardizer's circular dimensions "
                             f"{list(standardizer.circular)} are not the model's "
                             f"{list(config.circular)}")
        for name in Standardizer.arrays():
            value = getattr(standardizer, name)
            self.register_buffer(name, torch.as_tensor(np.asarray(value), dtype=torch.float32))
        self.inputs = config.inputs
        self.uses_reference = config.inputs.reference == "last" and \
            any(c >= 0 for c in config.reference)
        self.conditioner = build_conditioner(config.conditioner,
                                             config.inputs.width(config.features))
        self.head_dim = self.conditioner.embedding_dim + config.query_dim
        self.context_dim = self.head_dim + (config.target_dim if self.uses_reference else 0)

    # --- what the contract declares --------------------------------------------------------
    @property
    def input_spec(self) -> InputSpec:
        """The shapes it takes and its training data's range (the standardization)."""
        c = self.config
        return InputSpec(c.features, c.query_dim, c.target_dim,
                         (self.context_loc, self.context_scale),
                         (self.query_loc, self.query_scale))

    @property
    def device(self) -> torch.device:
        """Where its parameters and buffers are."""
        return self.context_loc.device

    @property
    def standardizer(self) -> Standardizer:
        """The standardization inside the model (float64)."""
        return Standardizer(**{name: getattr(self, name).double().cpu().numpy()
                               for name in Standardizer.arrays()},
                            circular=self.config.circular)

    @property
    def recurrent(self) -> bool:
        """Whether the streaming step applies: the conditioner carries a recurrent state."""
        return isinstance(self.conditioner, RecurrentConditioner)

    @property
    def embedding_dim(self) -> int:
        """``E``, the length of the conditioner's embedding."""
        return self.conditioner.embedding_dim

    def zero_state(self, count: int, like: Tensor) -> object:
        """The conditioner's state for ``count`` empty histories (``like``'s device, dtype)."""
        return self.conditioner.zero_state(count, like)

    def forward(self, context: Tensor, lengths: Tensor, query: Tensor | None = None,
                sequence: Tensor | None = None) -> Distribution:
        """``p(target | context)`` in physical units, batch shape ``[B]`` (``sequence``: which
        rows nest as prefixes, see ``tasks.Batch``)."""
        return self.distribution(self.embed(context, lengths, query, sequence))

    def predict(self, batch: Batch) -> Distribution:
        """The estimator contract: a ``Batch`` to its beliefs (batch ``[B]``, physical units)."""
        return self(batch.context, batch.lengths, batch.query, batch.sequence)

    def training_loss(self, batch: Batch) -> Tensor:
        """The scalar loss ``fit`` minimizes: the mean negative log-likelihood (nats)."""
        return -self.predict(batch).log_prob(batch.target).mean()

    def belief(self, context: Tensor, lengths: Tensor, query: Tensor | None = None,
               single: bool = False, samples: int = 4096, seed: int = 0) -> Belief:
        """A validated ``Belief`` (batch ``[B]``, or ``[]`` with ``single``) for a batch of
        raw contexts ``context [B, T, F]``, ``lengths [B]`` (the context is embedded once,
        in evaluation mode). Gradients reach the model's parameters and ``context`` (where
        it requires them) through ``log_prob`` and ``rsample``.

        Raises:
            InputError: what ``input_spec.check`` refuses (wrong shapes, NaN or infinite
                values, empty histories, times that do not increase, values far outside
                the training data, or a missing or unexpected query).
        """
        self.input_spec.check(context, lengths, query)
        was_training = self.training
        self.eval()
        try:
            vector = self.embed(context, lengths, query)
        finally:
            self.train(was_training)
        return Belief(ModelSource(self, vector), single=single, samples=samples, seed=seed)

    def checkpoint(self) -> dict:
        """Plain data (config, tensors) that ``from_checkpoint`` rebuilds the model from."""
        return {"format": "flowbelief-model", "kind": self.kind, "version": MODEL_FORMAT_VERSION,
                "config": self.config.to_dict(), "state_dict": self.state_dict()}

    @classmethod
    def from_checkpoint(cls, data: dict) -> LearnedEstimator:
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

    # --- context vectors and their beliefs ---------------------------------------------------
    def embed(self, context: Tensor, lengths: Tensor, query: Tensor | None = None,
              sequence: Tensor | None = None) -> Tensor:
        """``[B, context_dim]``: the context vector ``distribution`` takes, for raw (physical)
        inputs (``sequence``: which rows nest as prefixes, see ``tasks.Batch``).

        It holds the conditioner's embedding ``[B, E]``, the standardized query ``[B, Q]``
        and, where the target is modelled relative to a reference, that reference
        ``[B, D]`` (physical units).
        """
        return self.context_vector(self._embed_history(context, lengths, sequence), query,
                                   last_point(context, lengths))

    def context_vector(self, embedding: Tensor, query: Tensor | None, last: Tensor
                       ) -> Tensor:
        """``[B, context_dim]`` from the embedding ``[B, E]``, the query ``[B, Q]`` and the
        histories' last points ``[B, F]``."""
        parts = [embedding]
        if query is not None:
            parts.append(self._query_features(query, last))
        if self.uses_reference:
            parts.append(reference_of(last, self.config.reference))
        return torch.cat(parts, -1) if len(parts) > 1 else embedding

    def split(self, vector: Tensor) -> tuple[Tensor, Tensor | None]:
        """A context vector's head part ``[B, E + Q]`` and reference ``[B, D]`` (or None)."""
        if not self.uses_reference:
            return vector, None
        return vector[..., :self.head_dim], vector[..., self.head_dim:]

    def head_distribution(self, embedding: Tensor) -> Distribution:  # pragma: no cover
        """The head's belief over ``target - reference`` (physical units; the target itself
        without a reference) for the head part ``[B, E + Q]`` of a context vector."""
        raise NotImplementedError

    def distribution(self, vector: Tensor) -> Distribution:
        """The belief (physical units) for a context vector from ``embed``; batch ``[B]``."""
        embedding, reference = self.split(vector)
        return self._shifted(self.head_distribution(embedding), reference)

    def frozen_distribution(self) -> Callable[[Tensor], Distribution]:
        """``distribution`` with the weights as they are now, prepared once: for serving many
        beliefs (e.g. a streaming filter); it does not see later changes to the weights."""
        return self._serving(self._frozen_head())

    def compiled_distribution(self, samples: int = 100
                              ) -> Callable[[Tensor], Distribution]:
        """``frozen_distribution`` served through ``torch.compile`` (where ``compilable``).

        Raises:
            InputError: the model is not one that compiles.
        """
        raise InputError(f"a {self.kind!r} model is not served compiled")

    def standardized_offset(self) -> float:
        """Add to a physical log-density to get the standardized one: ``sum(log scale)``."""
        return float(self.target_scale.log().sum())

    # --- the streaming step --------------------------------------------------------------
    def frozen_step(self) -> StepBatch:
        """One more point for each of ``K`` streamed histories (physical units, time last)
        with the weights and standardization as they are now, prepared once: for a
        streaming filter, which steps the same net at every update, without gradients.
        Values far out are refused; it does not see later changes to the weights.

        The step takes ``(points [K, F], state, previous [K, F], first [K])`` (``state``
        from ``zero_state`` at the start; ``previous``: each history's previous point,
        anything where ``first``) and gives the embeddings ``[K, E]`` (``context_vector``
        of them and the points is what ``distribution`` takes) and the new state.
        """
        check = RangeCheck(self.context_loc, self.context_scale, "the observation")
        loc, scale = self.context_loc.detach().clone(), self.context_scale.detach().clone()
        deltas = self.inputs.deltas
        delta_standardization = (self.delta_loc.detach().clone(),
                                 self.delta_scale.detach().clone()) if deltas else None
        step = self.conditioner.step
        if self.recurrent:
            with torch.no_grad():
                step = self.conditioner.frozen_step(loc.new_zeros(1, self.inputs.width(len(loc))))

        def step_batch(point: Tensor, hidden: object, previous: Tensor, first: Tensor
                       ) -> tuple[Tensor, object]:
            check(point)
            steps = point - torch.where(first[:, None], point, previous)
            # _step_features without its mask: every streamed point is valid
            return step(standardized_steps(point, steps, first, loc, scale,
                                           delta_standardization, self.inputs.absolute), hidden)

        return step_batch

    def _step_batch(self, point: Tensor, hidden: object, previous: Tensor, first: Tensor
                    ) -> tuple[Tensor, object]:
        """``frozen_step``'s step with the weights as they are at each call (and gradients)."""
        check_range(point, self.context_loc, self.context_scale, "the observation")
        deltas = point - torch.where(first[:, None], point, previous)
        scaled = self._step_features(point, deltas, first.new_ones(()), first)
        return self.conditioner.step(scaled, hidden)

    # --- the parts ---------------------------------------------------------------------------
    def _step_features(self, points: Tensor, deltas: Tensor, valid: Tensor,
                       first: Tensor) -> Tensor:
        """The network's standardized input for raw ``points [..., F]``.

        The points, and with ``inputs.deltas`` their ``deltas [..., F]`` to the step before
        (``first``: no step before); zero where not ``valid``.
        """
        delta_standardization = (self.delta_loc, self.delta_scale) if self.inputs.deltas \
            else None
        return standardized_steps(points, deltas, first, self.context_loc, self.context_scale,
                                  delta_standardization, self.inputs.absolute) * valid[..., None]

    def _query_features(self, query: Tensor, last: Tensor) -> Tensor:
        """``[B, Q]``: the standardized query for the last context points ``last [B, F]``.

        With ``inputs.time = "relative"`` it is the time ahead of the last observation.
        """
        if self.inputs.time == "relative":
            return (query - last[:, -1:] - self.ahead_loc) / self.ahead_scale
        return (query - self.query_loc) / self.query_scale

    def _embed_history(self, context: Tensor, lengths: Tensor,
                       sequence: Tensor | None = None) -> Tensor:
        """``[B, E]``: the conditioner's embedding of raw (physical) contexts ``[B, T, F]``."""
        steps = torch.arange(context.shape[1], device=context.device)
        valid = steps[None] < lengths[:, None]
        deltas = step_deltas(context, lengths) if self.inputs.deltas else context
        scaled = self._step_features(context, deltas, valid,
                                     (steps == 0)[None].expand_as(valid))
        if sequence is None:
            return self.conditioner(scaled, lengths)
        return self.conditioner.forward_prefixes(scaled, lengths, sequence)

    def _shifted(self, dist: Distribution, reference: Tensor | None) -> Distribution:
        """``dist`` moved by ``reference [B, D]`` (an exact shift; None: unchanged)."""
        if reference is None:
            return dist
        if isinstance(dist, NormalizingFlow):
            return NormalizingFlow(ComposedTransform(Shift(-reference), dist.transform),
                                   dist.base)
        return TransformedDistribution(dist, Shift(reference))

    def _frozen_head(self) -> Callable[[Tensor], Distribution]:
        """``head_distribution`` prepared once (see ``frozen_distribution``)."""
        return self.head_distribution

    def _serving(self, head: Callable[[Tensor], Distribution]
                 ) -> Callable[[Tensor], Distribution]:
        """``context vector -> belief`` from a ``head`` that takes the head part."""
        def distribution(vector: Tensor) -> Distribution:
            embedding, reference = self.split(vector)
            return self._shifted(head(embedding), reference)

        return distribution


class FlowModel(LearnedEstimator):
    """Conditional normalizing flow ``p(target | context)`` with standardization inside.

    The flow's parameters live in zuko modules (``self.flow``). The paper's affine flow is
    evaluated by ``flowbelief.models.fused`` (the same function in far fewer tensor operations)
    while ``fused`` is true, its default where the flow has that form; set it to False
    to evaluate the zuko blocks one by one. A flow with circular dimensions
    (``config.circular``, ``flowbelief.models.circular``) has not that form: it is never
    fused, compiled or run by the native kernels (``fused`` is False).
    """

    kind = "flow"

    def __init__(self, config: ModelConfig, standardizer: Standardizer | None = None) -> None:
        super().__init__(config, standardizer)
        self.flow = circular.build_flow(config.flow, config.target_dim, self.head_dim,
                                        config.circular)
        self.fused = fusable(self.flow)

    @property
    def compilable(self) -> bool:
        """The fused affine flow over a normal base compiles (``compiled_distribution``)."""
        return self.fused and not self.config.flow.base_df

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
            programs = CompiledFlow(self._packed())
        try:
            programs.warm_up(torch.zeros(1, self.head_dim), samples=samples)
        except Exception as error:  # torch.compile's failures come in many types
            raise RuntimeError(
                f"compile=True: torch.compile failed ({type(error).__name__}: {error}). It "
                "needs a working C++ compiler for its CPU backend; use compile=False to "
                "serve uncompiled") from error
        return self._serving(programs.distribution)

    def _packed(self) -> PackedFlow:
        """The flow's parameters packed for ``distribution`` (pack once to serve many)."""
        return PackedFlow.pack(self.flow, self.head_loc, self.head_scale)

    def _frozen_head(self) -> Callable[[Tensor], NormalizingFlow]:
        """The flow with its parameters packed once (see the base class)."""
        if not self.fused:
            return self.head_distribution
        with torch.no_grad():
            packed = self._packed()
        return partial(self.head_distribution, packed=packed)

    def head_distribution(self, embedding: Tensor, packed: PackedFlow | None = None
                          ) -> NormalizingFlow:
        """The flow for the head part of a context vector, in physical units; batch ``[B]``.

        Args:
            embedding: ``[B, E + Q]``.
            packed: parameters from ``_packed()`` (by default packed anew, which keeps
                gradients flowing); only used while ``fused``.
        """
        if self.fused:
            packed = self._packed() if packed is None else packed
            return packed.distribution(embedding)
        standardized = self.flow(embedding)
        to_standard = AffineTransform(-self.head_loc / self.head_scale,
                                      1.0 / self.head_scale, event_dim=1)
        return NormalizingFlow(ComposedTransform(to_standard, standardized.transform),
                               standardized.base)


@dataclass(frozen=True)
class FlowOptions:
    """The flow's ``[model.options]``: none (its architecture is ``[model.flow]`` and
    ``[model.conditioner]``)."""


def build_flow(spec: ModelSpec, data: TaskData, standardizer: Standardizer,
               vehicle: dict | None = None, dataset: TrajectoryDataset | None = None
               ) -> FlowModel:
    """A fresh flow of ``spec`` sized for the task ``data`` (the registry's builder;
    ``vehicle`` and ``dataset`` are not used)."""
    return FlowModel(ModelConfig.sized(spec, data), standardizer)


def load_flow(checkpoint: dict, standardizer: Standardizer | None = None) -> FlowModel:
    """The flow saved as ``checkpoint`` (the registry's loader; it holds its own
    standardization)."""
    return FlowModel.from_checkpoint(checkpoint)
