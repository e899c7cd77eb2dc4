"""The next point at an unknown time as an exact mixture over the gap: ``gap-flow``.

On the history task the next kept point comes an unknown number of time steps ``g`` after
the last observation. A ``GapFlow`` learns the belief at a *known* target time,
``p(x | h, t)`` (a conditional flow trained on each pair's true target time), and a gap law
``p(g | h)`` fitted on the training trajectories (``GapLaw``); its belief is the mixture

    p(x | h) = sum_g p(g | h) p(x | h, t_last + g dt),

exact, not a bound. On simulated data it scored closer to the particle filter than a flow
that learns the marginal directly (see the docs' results page).
"""

from __future__ import annotations

__all__ = ["GapFlow", "GapFlowOptions", "GapLaw", "GapMixture", "build_gap_flow",
           "load_gap_flow"]

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor
from torch.distributions import Categorical, Distribution, constraints

from flowbelief.data.inputs import last_point, reference_columns
from flowbelief.data.tasks import Batch, Standardizer, TaskData
from flowbelief.data.trajectories import DatasetError, TrajectoryDataset
from flowbelief.evaluation.blocks import align_down, block_rows, draw_blocks, normal_chunk_sizes
from flowbelief.models.base import FlowModel, ModelConfig, ModelSpec
from flowbelief.schema import ConfigError, from_dict
from flowbelief.validation import InputError
from flowbelief.vehicle.model import VehicleConfig

GRID_TOLERANCE = 1e-3  # a time step may differ from a multiple of the grid by this fraction
PRIOR_COUNTS = 10.0  # pseudo-observations pulling each gap's hazard to the pooled one
TAIL_MASS = 1e-9  # without a known end of recording: stop where less is left
MAX_GAPS = 4096
ROW_BYTES = 4096  # working bytes of one flow evaluation (``evaluation.blocks`` budget)
ROW_ALIGN = 64  # rows per sampled block: a multiple (each row meets the same kernels)


@dataclass(frozen=True)
class GapLaw:
    """The law of the gap to the next point, in steps of a time grid.

    Args:
        step: the grid's time step (the data's time unit).
        log_pmf: ``(G,)`` ``log P(gap = g steps)``, ``g = 1 .. G``, when nothing truncates it.
        end: the time every trajectory's recording ends (simulated data: the horizon), or
            None (no end known: the gap is not truncated).
    """

    step: float
    log_pmf: tuple[float, ...]
    end: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "log_pmf", tuple(float(v) for v in self.log_pmf))
        if not (math.isfinite(self.step) and self.step > 0):
            raise ValueError(f"the gap law's step must be positive, got {self.step!r}")
        if not self.log_pmf or not math.isfinite(max(self.log_pmf)):
            raise ValueError("the gap law needs at least one gap of positive probability")

    @property
    def gaps(self) -> int:
        """``G``, the largest gap (in steps) of positive probability."""
        return len(self.log_pmf)

    def to_dict(self) -> dict:
        """Plain data (JSON-ready; ``-inf`` as None) that ``from_dict`` reads back."""
        return {"step": self.step, "end": self.end,
                "log_pmf": [v if math.isfinite(v) else None for v in self.log_pmf]}

    @classmethod
    def from_dict(cls, values: dict) -> GapLaw:
        """The inverse of ``to_dict``."""
        return cls(float(values["step"]),
                   tuple(-math.inf if v is None else float(v) for v in values["log_pmf"]),
                   None if values.get("end") is None else float(values["end"]))

    @classmethod
    def fit(cls, dataset: TrajectoryDataset, end: float | None = None) -> GapLaw:
        """The gap law of ``dataset``'s consecutive points, as a discrete hazard.

        The time grid is the smallest time step between consecutive points; every step must
        be a whole number of it. Each gap's hazard ``P(g | gap >= g)`` is its count over the
        points at risk, with ``PRIOR_COUNTS`` pseudo-counts at the pooled hazard (so gaps
        seldom or never seen in training keep a positive probability). With ``end``, each
        trajectory's last point is censored there (it would have had a next point had the
        recording gone on); without it the law runs on with the pooled hazard until
        ``TAIL_MASS`` is left.

        Raises:
            DatasetError: no trajectory with two points, or time steps off a common grid.
        """
        steps = dataset.time_steps()
        if steps.size == 0:
            raise DatasetError("a gap law needs trajectories with at least two points")
        step = float(steps.min())
        ratio = steps / step
        gaps = np.round(ratio).astype(np.int64)
        if step <= 0 or np.any(np.abs(ratio - gaps) > GRID_TOLERANCE * np.maximum(gaps, 1)):
            worst = float(steps[np.argmax(np.abs(ratio - gaps))])
            raise DatasetError(
                f"model.kind = 'gap-flow' needs observations on a regular time grid (every "
                f"time step a whole number of the smallest, {step:g}); a step of {worst:g} "
                "is not. Use model.kind = 'flow' for irregularly sampled data")
        censored = np.zeros(0, dtype=np.int64)
        if end is not None:
            last = dataset.times[dataset.offsets[1:][dataset.lengths > 0] - 1]
            censored = np.floor((end - last) / step + GRID_TOLERANCE).astype(np.int64)
            censored = censored[censored > 0]
        size = int(max(gaps.max(), censored.max() if censored.size else 0))
        counts = np.bincount(gaps, minlength=size + 1)

        def at_least(c: np.ndarray) -> np.ndarray:  # [k - 1]: how many are >= k, k = 1..size
            return c[::-1].cumsum()[::-1][1:]

        events = counts[1:].astype(np.float64)
        at_risk = at_least(counts) + at_least(np.bincount(censored, minlength=size + 1))
        pooled = events.sum() / at_risk.sum()
        hazard = (events + PRIOR_COUNTS * pooled) / (at_risk + PRIOR_COUNTS)
        if end is None and pooled < 1:  # run on with the pooled hazard
            survive = float(np.prod(1 - hazard))
            extra = 0 if survive <= TAIL_MASS else int(math.ceil(
                math.log(TAIL_MASS / survive) / math.log1p(-pooled)))
            hazard = np.concatenate([hazard, np.full(min(extra, MAX_GAPS - size), pooled)])
        hazard = hazard[:MAX_GAPS]
        if end is None:
            hazard[-1] = 1.0  # the rest of the mass on the last gap: the law sums to one
        with np.errstate(divide="ignore"):
            log_survive = np.concatenate([[0.0], np.cumsum(np.log1p(-hazard))[:-1]])
            log_pmf = np.log(hazard) + log_survive
        keep = np.nonzero(np.isfinite(log_pmf))[0]
        return cls(step, tuple(log_pmf[: keep.max() + 1]), end)

    def weights(self, last: Tensor) -> tuple[Tensor, Tensor]:
        """For histories whose last points are at times ``last [B]``: the gaps' times ahead
        ``[G]`` and their log-weights ``[B, G]`` (normalized per history; ``-inf`` where
        the gap passes the end of the recording).

        Raises:
            InputError: a last point at or after the end of the recording.
        """
        log_pmf = torch.tensor(self.log_pmf, dtype=torch.float64, device=last.device)
        ahead = torch.arange(1, self.gaps + 1, dtype=torch.float64, device=last.device)
        logw = log_pmf.expand(last.shape[0], -1)
        if self.end is not None:
            room = torch.floor((self.end - last.double()) / self.step + GRID_TOLERANCE)
            if last.numel() and bool((room < 1).any()):
                raise InputError(f"a history ends at or after the end of the recording "
                                 f"(t = {self.end:g}): there is no next point to predict")
            logw = torch.where(ahead[None] <= room[:, None], logw, -torch.inf)
        logw = logw - torch.logsumexp(logw, 1, keepdim=True)
        return ahead * self.step, logw


class GapMixture(Distribution):
    """``sum_g w_g p_g(x)``: a mixture over the gap of one component family.

    Args:
        component: ``vectors [K, C] -> distribution`` with batch ``[K]``, event ``[D]``.
        vectors: ``[B, G, C]`` each history's component context vectors.
        log_weights: ``[B, G]`` normalized log-weights (``-inf``: no such component).
    """

    arg_constraints: dict = {}
    support = constraints.real_vector
    has_rsample = False

    def __init__(self, component: Callable[[Tensor], Distribution], vectors: Tensor,
                 log_weights: Tensor, dim: int) -> None:
        self.component = component
        self.vectors = vectors
        self.log_weights = log_weights.to(vectors.dtype)
        # columns beyond every history's support are dropped (no work for them)
        used = torch.isfinite(self.log_weights).any(0)
        width = int(used.nonzero().max()) + 1 if used.any() else 1
        self.vectors, self.log_weights = self.vectors[:, :width], self.log_weights[:, :width]
        super().__init__(torch.Size([vectors.shape[0]]), torch.Size([dim]),
                         validate_args=False)

    def log_prob(self, value: Tensor) -> Tensor:
        """``[*S, B]`` log-density of ``value [*S, B, D]`` (a log-sum-exp over the gaps)."""
        b, g, c = self.vectors.shape
        shape = value.shape[:-1]
        points = value.expand(*torch.broadcast_shapes(shape, (b,)), self.event_shape[0])
        lead = points.reshape(-1, b, points.shape[-1])  # [N, B, D]
        out = []
        # the components the weights allow only (the others would add -inf)
        rows = torch.isfinite(self.log_weights).reshape(-1).nonzero()[:, 0]
        # blocks of components (whole 64s) and of draws (whole 16s) within the budget
        width = align_down(block_rows(ROW_BYTES), ROW_ALIGN)
        groups = [(r, self.component(self.vectors.reshape(b * g, c)[r]))
                  for r in rows.split(width)]
        per = max(1, block_rows(ROW_BYTES) // max(min(width, len(rows)), 1))
        for part in lead.split(draw_blocks(lead.shape[0], per)):
            n = part.shape[0]
            lp = torch.full((n, b * g), -torch.inf, dtype=self.log_weights.dtype,
                            device=value.device)
            for r, dist in groups:
                lp[:, r] = dist.log_prob(part[:, r // g]).to(lp.dtype)  # [n, R]
            out.append(torch.logsumexp(lp.reshape(n, b, g) + self.log_weights, -1))
        return torch.cat(out).reshape(points.shape[:-1])

    def sample(self, sample_shape: torch.Size | tuple = ()) -> Tensor:
        """Draws ``[*sample_shape, B, D]``: a gap from its law, then a point from its
        component."""
        shape = torch.Size(sample_shape)
        b, _, c = self.vectors.shape
        with torch.no_grad():
            gaps = Categorical(logits=self.log_weights).sample(shape)  # [*S, B]
            chosen = self.vectors[torch.arange(b, device=gaps.device).expand_as(gaps), gaps]
            draws = torch.cat([self.component(part).sample()
                               for part in chosen.reshape(-1, c).split(self._sample_blocks(
                                   gaps.numel(), gaps.device))])
        return draws.reshape(*shape, b, self.event_shape[0])

    def _sample_blocks(self, rows: int, device: torch.device) -> list[int]:
        """Blocks of ``rows`` component draws within the budget whose base draws, one
        block after another, are those of one pass (``blocks.normal_chunk_sizes``)."""
        per = align_down(block_rows(ROW_BYTES), ROW_ALIGN)
        return normal_chunk_sizes(rows, self.event_shape[0], per, device)


class GapFlow(FlowModel):
    """A flow at the known target time, mixed over a fitted gap law (the history task).

    Its context vector is ``[embedding E, t_last, reference D]``; ``distribution`` builds
    the ``GapMixture`` over the gaps ``g = 1 .. G``, each component the flow at target time
    ``t_last + g step``. It trains on each pair's true target time (``Batch.target_time``,
    the label's time stamp) and predicts without it. The gap law lives in
    ``config.options["gap_law"]`` (``GapLaw.to_dict``).
    """

    kind = "gap-flow"

    def __init__(self, config: ModelConfig, standardizer: Standardizer | None = None) -> None:
        if config.query_dim:
            raise ValueError("a gap-flow predicts the next point at an unknown time: its task "
                             "(history, known_time = false) has no query")
        if "gap_law" not in config.options:
            raise ValueError("a gap-flow needs options['gap_law'] (GapLaw.to_dict())")
        unknown = set(config.options) - {"gap_law"}
        if unknown:
            raise ValueError(f"unknown gap-flow options {sorted(unknown)}; known: ['gap_law']")
        self.law = GapLaw.from_dict(config.options["gap_law"])
        inner = dataclasses.replace(config, query_dim=1, options={})
        if standardizer is None:
            standardizer = Standardizer(
                np.zeros(config.target_dim), np.ones(config.target_dim),
                np.zeros(config.features), np.ones(config.features), np.zeros(1), np.ones(1),
                circular=config.circular)
        super().__init__(inner, standardizer)
        self.config = config  # the public one: no query
        self.context_dim = self.head_dim + (config.target_dim if self.uses_reference else 0)

    @classmethod
    def from_known_time(cls, model: FlowModel, law: GapLaw) -> GapFlow:
        """The gap-flow of a flow trained with the target time known (``task.known_time``,
        the same pairs), mixed over ``law``: no training (the weights are copied).

        Raises:
            ValueError: ``model`` is not a flow with a one-dimensional query.
        """
        if type(model) is not FlowModel or model.config.query_dim != 1:
            raise ValueError("from_known_time needs a flow (model.kind = 'flow') trained "
                             "with the target time known (a query of one value)")
        config = dataclasses.replace(model.config, query_dim=0,
                                     options={"gap_law": law.to_dict()})
        mixed = cls(config, model.standardizer)
        if next(model.parameters()).dtype == torch.float64:
            mixed = mixed.double()
        mixed.load_state_dict(model.state_dict())
        return mixed

    @property
    def compilable(self) -> bool:
        """A mixture is not served compiled."""
        return False

    def context_vector(self, embedding: Tensor, query: Tensor | None, last: Tensor
                       ) -> Tensor:
        """``[B, E + 1 (+ D)]``: the embedding, the last point's time and the reference."""
        if query is not None:
            raise InputError("a gap-flow predicts the next point at an unknown time: it "
                             "takes no query (train a known-time flow to give one)")
        # the flow's own vector without a query is [embedding, reference]: t_last goes between
        vector = super().context_vector(embedding, None, last)
        e = embedding.shape[-1]
        return torch.cat([vector[:, :e], last[:, -1:], vector[:, e:]], -1)

    def _known_time_vector(self, embedding: Tensor, target_time: Tensor, last: Tensor
                           ) -> Tensor:
        """The component's context vector ``[B, E + 1 (+ D)]`` at ``target_time [B, 1]``
        (the known-time flow's own ``context_vector``)."""
        return super().context_vector(embedding, target_time.to(embedding.dtype), last)

    def _components(self, vector: Tensor) -> tuple[Tensor, Tensor]:
        """For context vectors ``[B, C]``: the components' vectors ``[B, G, C]`` and the
        gaps' log-weights ``[B, G]``."""
        e = self.conditioner.embedding_dim
        embedding, t_last = vector[:, :e], vector[:, e]
        ahead, logw = self.law.weights(t_last.detach())
        b, g = logw.shape
        times = (t_last.double()[:, None] + ahead[None]).to(vector.dtype)  # [B, G]
        last = t_last[:, None].expand(b, g).reshape(-1, 1)
        query = self._query_features(times.reshape(-1, 1), last)
        parts = [embedding[:, None].expand(b, g, e), query.reshape(b, g, 1)]
        if self.uses_reference:
            ref = vector[:, e + 1:]
            parts.append(ref[:, None].expand(b, g, ref.shape[-1]))
        return torch.cat(parts, -1), logw

    def _mixture(self, vector: Tensor, component: Callable[[Tensor], Distribution]
                 ) -> GapMixture:
        """The ``GapMixture`` for context vectors ``[B, C]`` with a component family."""
        vectors, logw = self._components(vector)
        return GapMixture(component, vectors, logw, self.config.target_dim)

    def _known_time_distribution(self, vector: Tensor) -> Distribution:
        """The flow at a known time for component vectors ``[K, E + 1 (+ D)]``."""
        return super().distribution(vector)

    def distribution(self, vector: Tensor) -> GapMixture:
        """The belief (physical units) for context vectors from ``embed``; batch ``[B]``."""
        return self._mixture(vector, self._known_time_distribution)

    def frozen_distribution(self) -> Callable[[Tensor], Distribution]:
        """``distribution`` with the flow's parameters packed once (see the base class)."""
        component = self._serving(self._frozen_head())
        return lambda vector: self._mixture(vector, component)

    def training_loss(self, batch: Batch) -> Tensor:
        """The mean negative log-likelihood at each pair's true target time (nats)."""
        if batch.target_time is None:
            raise InputError("a gap-flow trains on each pair's target time (Batch."
                             "target_time); this batch has none")
        last = last_point(batch.context, batch.lengths)
        embedding = self._embed_history(batch.context, batch.lengths, batch.sequence)
        vector = self._known_time_vector(embedding, batch.target_time[:, None], last)
        return -self._known_time_distribution(vector).log_prob(batch.target).mean()


@dataclass(frozen=True)
class GapFlowOptions:
    """The gap-flow's ``[model.options]``: none (its gap law is fitted on the training
    trajectories, and kept in the checkpoint's options)."""


def build_gap_flow(spec: ModelSpec, data: TaskData, standardizer: Standardizer,
                   vehicle: dict | None = None, dataset: TrajectoryDataset | None = None
                   ) -> GapFlow:
    """A fresh ``GapFlow`` for the history task ``data`` (the registry's builder): the gap
    law fitted on ``dataset`` (censored at the vehicle's horizon for simulated data), the
    known-time query's standardization fitted on the pairs' target times."""
    task = data.config
    if not task.time_unknown:
        raise ConfigError("model.kind = 'gap-flow' is for the history task with the target "
                          "time unknown (task.kind = 'history', known_time = false, a horizon "
                          "in points); with the time known, use model.kind = 'flow'")
    if task.horizon != 1:
        raise ConfigError("model.kind = 'gap-flow' mixes over the gap to the next point "
                          f"(task.horizon = 1), got horizon = {task.horizon}")
    if dataset is None:
        raise ConfigError("model.kind = 'gap-flow' fits its gap law on the training "
                          "trajectories in memory (data.streaming = true cannot fit it)")
    from_dict(GapFlowOptions, spec.options, "model.options")  # none: refuses any
    end = VehicleConfig.from_dict(vehicle).horizon if vehicle is not None else None
    try:
        law = GapLaw.fit(dataset, end=end)
    except DatasetError as error:
        raise ConfigError(str(error)) from None
    known = dataclasses.replace(
        data, config=dataclasses.replace(task, known_time=True),
        query=torch.as_tensor(data.target_time[:, None], dtype=torch.float32))
    inner = known.fit_standardizer(dataset, spec.inputs)
    config = ModelConfig(
        data.feature_dim, data.target_dim, 0, spec.conditioner, spec.flow,
        {"gap_law": law.to_dict()}, inputs=spec.inputs,
        reference=reference_columns(task.target_columns,
                                    data.feature_names[:data.observation_dim], data.circular),
        circular=data.circular)
    return GapFlow(config, inner)


def load_gap_flow(checkpoint: dict, standardizer: Standardizer | None = None) -> GapFlow:
    """The gap-flow saved as ``checkpoint`` (the registry's loader)."""
    return GapFlow.from_checkpoint(checkpoint)
