"""Online estimation: a streaming filter that updates its belief one observation at a time.

For recurrent conditioners (RNN, GRU, LSTM) the hidden state is carried, so an update
costs O(1) in the history length. The others re-embed what they see: a model trained on a
window of the last ``task.window`` points keeps only that window, so an update costs
O(window); one trained on whole histories (a Transformer without a window) sees the whole
history, so its update cost grows with it, unless ``max_history`` bounds it. Either way the
streamed belief equals the batch belief on the same history (with ``max_history``: on its
last ``max_history`` points).
"""

from __future__ import annotations

__all__ = ["StreamingFilter"]

from collections import deque
from typing import TYPE_CHECKING

import numpy as np
import torch

from flowbelief.belief import Belief
from flowbelief.contract import Streaming
from flowbelief.validation import InputError, as_count, as_numbers

if TYPE_CHECKING:
    from flowbelief.runs.estimator import Estimator


class StreamingFilter:
    """``update(t, observation) -> Belief``; ``reset()`` starts a new trajectory.

    The model's weights are read once, when the filter is made: make a new one after
    training the model further.

    Args:
        estimator: a loaded ``flowbelief.Estimator`` (history or filter task).
        samples: Monte-Carlo size of each belief's ``mean``/``cov``/HPD (computed lazily).
        max_history: for models that re-embed their history and were trained on whole
            histories: keep only this many latest points (bounded cost per update).
        compile: serve the beliefs' ``log_prob`` and ``sample`` through ``torch.compile``
            (recurrent flow models of the paper's affine family): their flow part runs
            about twice as fast, a whole update 15-30 % faster (measured, see the
            README), after compiling once when the filter is made (16 s to two minutes,
            measured; it needs the C++ compiler torch.compile's CPU backend uses).

    Raises:
        InputError: a temporal model, bad ``samples`` or ``max_history``, or ``compile``
            for a model it does not apply to.
        RuntimeError: ``compile`` where torch.compile does not work (no C++ compiler).
    """

    def __init__(self, estimator: Estimator, samples: int = 1000,
                 max_history: int | None = None, compile: bool = False) -> None:
        task = estimator.task
        if task.kind == "temporal":
            raise InputError("streaming needs a history or filter model, not a temporal one")
        self.estimator = estimator
        self.model = estimator.model
        self.samples = as_count(samples, "samples", minimum=2)
        self.recurrent = (isinstance(self.model, Streaming) and self.model.recurrent
                          and task.window is None)
        if max_history is not None:
            max_history = as_count(max_history, "max_history")
        self.features = len(estimator.standardizer.context_loc)
        if compile and not (self.recurrent and self.model.compilable):
            raise InputError("compile=True serves recurrent flow models of the affine family "
                             "(family 'maf', conditioner rnn, gru or lstm, no window); this "
                             "model is not one")
        if self.recurrent:
            self._distribution = (self.model.compiled_distribution(self.samples) if compile
                                  else self.model.frozen_distribution())
            self.kept = 1
        else:
            windows = [w for w in (task.window, max_history) if w is not None]
            self.kept = min(windows) if windows else None
        self.reset()

    def reset(self) -> None:
        """Forget the history (a new trajectory begins)."""
        self.times: deque[float] = deque(maxlen=self.kept)
        self.observations: deque[np.ndarray] = deque(maxlen=self.kept)
        self._count = 0
        self._state = None

    def __len__(self) -> int:
        """The number of observations since the last ``reset``."""
        return self._count

    def _check(self, observation: object) -> np.ndarray:
        obs = as_numbers(observation, "the observation").reshape(-1)
        if obs.shape != (self.features - 1,):
            raise InputError(f"an observation has {self.features - 1} values, got "
                             f"{obs.shape[0]}")
        return obs

    @torch.inference_mode()
    def update(self, t: float, observation: object, at: float | None = None) -> Belief:
        """Add one observation at time ``t``; return the belief given the history so far.

        For the history task this is the belief over the next kept point (the filter
        task: over the current state). ``at`` is the target time for ``known_time`` models.
        An update that raises leaves the filter as it was.

        Raises:
            InputError: a bad time, observation or ``at`` (the filter is unchanged).
        """
        t = float(as_numbers(t, "t", ndim=0))
        obs = self._check(observation)
        if not self.recurrent:
            if self.times and t <= self.times[-1]:  # before a window drops the last time
                raise InputError(f"times must strictly increase: got t = {t} after "
                                 f"t = {self.times[-1]}")
            times, observations = [*self.times, t], [*self.observations, obs]
            if self.kept is not None:
                times, observations = times[-self.kept:], observations[-self.kept:]
            belief = self.estimator.belief(np.array(times), np.stack(observations), at=at,
                                           samples=self.samples)
            self.times.append(t)
            self.observations.append(obs)
            self._count += 1
            return belief
        query = None
        if at is not None:
            query = torch.tensor([[float(as_numbers(at, "at", ndim=0))]])
        point = torch.as_tensor(np.append(obs, t), dtype=torch.float32)[None]
        embedding, self._state = self.model.step(point, self._state, query)
        self.times.append(t)
        self.observations.append(obs)
        self._count += 1
        return Belief(self._distribution(embedding), single=True, samples=self.samples)
