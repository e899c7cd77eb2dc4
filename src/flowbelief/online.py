"""Online estimation: a streaming filter over one track or many, one observation at a time.

In the shape filterpy users know: ``update(t, z)`` adds an observation (``z = None``, or a
row of NaN, for a missing one) and returns the belief given the history so far;
``predict(t)`` is the belief at time ``t`` without a new observation (models trained with
a target time); ``belief()`` is the latest belief; ``reset(track)`` starts a track anew;
``state_dict()`` / ``load_state_dict()`` let a robot restart without replaying the history.

A filter holds any number of independent tracks, named by integers or strings; one call
updates any subset of them (ragged: tracks update at different times), in one batch.

For recurrent conditioners (RNN, GRU, LSTM) each track's hidden state is carried, so an
update costs O(1) in the history length. The others re-embed what they see: a model trained
on a window of the last ``task.window`` points keeps only that window, so an update costs
O(window); one trained on whole histories (a Transformer without a window) sees the whole
history, so its update cost grows with it, unless ``max_history`` bounds it. Either way the
streamed belief equals the batch belief on the same history (with ``max_history``: on its
last ``max_history`` points).
"""

from __future__ import annotations

__all__ = ["StreamingFilter"]

import itertools
import math
import numbers
from collections import deque
from collections.abc import Hashable, Sequence

import numpy as np
import torch
from torch import Tensor

from flowbelief.belief import Belief
from flowbelief.belief_sources import ModelSource
from flowbelief.contract import Run, Streaming
from flowbelief.files import content_digest
from flowbelief.validation import (
    FLOAT32_MAX,
    MAX_DRAWS,
    MAX_TRACKS,
    InputError,
    as_count,
    as_numbers,
    check_range,
)

STATE_FORMAT = "flowbelief-stream"
STATE_VERSION = 1


class StreamingFilter:
    """Streaming beliefs for one track or many: ``update``, ``predict``, ``belief``,
    ``reset``, ``state_dict`` / ``load_state_dict``.

    The model's weights are read once, when the filter is made: make a new one after
    training the model further. The filter computes on the estimator's device.

    Args:
        estimator: a loaded ``flowbelief.TrainedEstimator`` (history or filter task).
        tracks: the number of tracks (named 0 .. n-1) or their names (integers or strings);
            at most ``MAX_TRACKS`` (1,000,000: about 2 KB each), checked before any is made.
        samples: Monte-Carlo size of each belief's ``mean``/``covariance_matrix``/HPD
            (computed lazily; at most ``MAX_DRAWS``, 10,000,000, over all its tracks).
        max_history: for models that re-embed their history and were trained on whole
            histories: keep only this many latest points (bounded cost per update).
        compile: serve the beliefs' ``log_prob`` and ``sample`` through ``torch.compile``
            (recurrent flow models of the paper's affine family), after compiling once
            when the filter is made (16 s to two minutes, measured; it needs the C++
            compiler torch.compile's CPU backend uses). Where flowbelief's compiled
            kernels are built, the plain filter is faster (0.58-0.62 against 0.98-1.04 ms
            an update, docs/speed.md); this serves where they are not. Compiled beliefs
            carry no gradients.

    Raises:
        InputError: a temporal model, bad ``tracks``, ``samples`` or ``max_history``, or
            ``compile`` for a model it does not apply to.
        RuntimeError: ``compile`` where torch.compile does not work (no C++ compiler).
    """

    def __init__(self, estimator: Run, tracks: int | Sequence[Hashable] = 1,
                 samples: int = 1000, max_history: int | None = None,
                 compile: bool = False) -> None:
        task = estimator.task
        if not task.sequence:
            raise InputError("streaming needs a history or filter model, not a temporal one")
        self.estimator = estimator
        self.model = estimator.model
        self.samples = as_count(samples, "samples", minimum=2, maximum=MAX_DRAWS)
        self.recurrent = (isinstance(self.model, Streaming) and self.model.recurrent
                          and task.window is None)
        if max_history is not None:
            max_history = as_count(max_history, "max_history")
        self.features = len(estimator.standardizer.context_loc)
        self.known_time = bool(task.known_time)
        self.device = estimator.device
        if compile and not (self.recurrent and self.model.compilable):
            raise InputError("compile=True serves recurrent flow models of the affine family "
                             "(family 'maf', conditioner rnn, gru or lstm, no window); this "
                             "model is not one")
        if self.recurrent:
            self._distribution = (self.model.compiled_distribution(self.samples) if compile
                                  else self.model.frozen_distribution())
            self._step = self.model.frozen_step()
            self.dtype = self.model.input_spec.context_range[0].dtype
            self.kept = 1
        else:
            self.dtype = torch.float64
            windows = [w for w in (task.window, max_history) if w is not None]
            self.kept = min(windows) if windows else None
        self.tracks: list[Hashable] = []
        self._rows: dict[Hashable, int] = {}
        self._clock = np.zeros(0)  # the last update's time per track (NaN: none)
        self._count = np.zeros(0, dtype=np.int64)  # observations since reset
        self._seen = np.zeros(0)  # the last observation's time (NaN: none)
        self._histories: list[tuple[deque, deque]] = []  # non-recurrent: what each track sees
        if self.recurrent:
            like = torch.empty(0, dtype=self.dtype, device=self.device)
            self._hidden = self.model.zero_state(0, like)
            self._last = like.new_zeros(0, self.features)
            self._embedding = like.new_zeros(0, self.model.embedding_dim)
        self.add_tracks(range(as_count(tracks, "tracks", maximum=MAX_TRACKS))
                        if isinstance(tracks, numbers.Integral) else tracks)

    # --- tracks --------------------------------------------------------------------------
    def add_tracks(self, tracks: Sequence[Hashable]) -> None:
        """Add new, empty tracks named ``tracks`` (integers or strings); a filter holds at
        most ``MAX_TRACKS`` tracks.

        Raises:
            InputError: a name that is not an integer or a string, one already taken, or
                more tracks than the bound (checked before any is read or made).
        """
        names = _track_names(tracks, MAX_TRACKS - len(self.tracks), len(self.tracks))
        if any(name in self._rows for name in names):
            raise InputError("track names must be unique (a name is repeated or taken)")
        n = len(names)
        for name in names:
            self._rows[name] = len(self.tracks)
            self.tracks.append(name)
            self._histories.append((deque(maxlen=self.kept), deque(maxlen=self.kept)))
        self._clock = np.concatenate([self._clock, np.full(n, math.nan)])
        self._count = np.concatenate([self._count, np.zeros(n, dtype=np.int64)])
        self._seen = np.concatenate([self._seen, np.full(n, math.nan)])
        if self.recurrent:
            zeros = self.model.zero_state(n, self._last)
            self._hidden = _map2(self._hidden, zeros, lambda a, b: torch.cat([a, b], -2))
            self._last = torch.cat([self._last, self._last.new_zeros(n, self.features)])
            self._embedding = torch.cat([self._embedding,
                                         self._embedding.new_zeros(n, self._embedding.shape[1])])

    def _select(self, track: object) -> tuple[list[int], bool]:
        """The rows of ``track`` (None: all) and whether the belief drops the batch axis."""
        if track is None:
            return list(range(len(self.tracks))), len(self.tracks) == 1
        if isinstance(track, numbers.Integral | str) and not isinstance(track, bool):
            return [self._row(track)], True
        if not hasattr(track, "__iter__"):
            raise InputError(f"track must be a name or a list of names, got {track!r}")
        rows = [self._row(name) for name in track]
        if len(set(rows)) != len(rows):
            raise InputError("a track is named twice in one call")
        if not rows:
            raise InputError("no tracks named")
        return rows, False

    def _row(self, name: object) -> int:
        try:
            return self._rows[name]
        except (KeyError, TypeError):
            known = ", ".join(map(repr, self.tracks[:5])) + (", ..." if len(self.tracks) > 5
                                                             else "")
            raise InputError(f"unknown track {name!r} (this filter's tracks: {known}; "
                             "add_tracks adds more)") from None

    def reset(self, track: object = None) -> None:
        """Forget the history of ``track`` (a name or a list; None: every track)."""
        rows, _ = self._select(track)
        index = torch.tensor(rows, dtype=torch.long)
        self._clock[rows] = math.nan
        self._seen[rows] = math.nan
        self._count[rows] = 0
        for row in rows:
            for part in self._histories[row]:
                part.clear()
        if self.recurrent:
            self._last[index.to(self.device)] = 0.0
            self._embedding[index.to(self.device)] = 0.0
            zeros = self.model.zero_state(len(rows), self._last)
            _assign(self._hidden, index.to(self.device), zeros)

    def __len__(self) -> int:
        """The number of observations since the last ``reset`` (a one-track filter)."""
        if len(self.tracks) != 1:
            raise TypeError(f"a filter of {len(self.tracks)} tracks: use count(track)")
        return int(self._count[0])

    def count(self, track: object = None) -> int | list[int]:
        """Observations since the last ``reset``: one number for one track, else a list."""
        rows, single = self._select(track)
        counts = [int(self._count[r]) for r in rows]
        return counts[0] if single else counts

    def history(self, track: object = None) -> tuple[np.ndarray, np.ndarray]:
        """``(times (T,), observations (T, O))``: what a track's next belief sees (the
        window, or only the last point for a recurrent model, whose hidden state holds the
        rest)."""
        rows, single = self._select(track)
        if not single:
            raise InputError("history() takes one track")
        row = rows[0]
        if self.recurrent:
            if int(self._count[row]) == 0:
                return np.zeros(0), np.zeros((0, self.features - 1))
            last = self._last[row].double().cpu().numpy()
            return last[-1:], last[None, :-1]
        times, observations = self._histories[row]
        return np.array(times, dtype=np.float64), np.array(observations).reshape(
            len(times), self.features - 1)

    @property
    def times(self) -> list[float]:
        """The times a one-track filter's next belief sees (see ``history``)."""
        return list(self.history()[0])

    # --- checks --------------------------------------------------------------------------
    def _times(self, t: object, rows: list[int], name: str = "t") -> np.ndarray:
        values = as_numbers(t, name)
        if values.ndim == 0:
            return np.full(len(rows), float(values))
        if values.shape != (len(rows),):
            raise InputError(f"{name} must be one number or one per track ({len(rows)}), got "
                             f"shape {values.shape}")
        return values

    def _observations(self, z: object, rows: list[int], single: bool
                      ) -> tuple[np.ndarray, np.ndarray]:
        """``(values [K, O], missing [K])``: None or an all-NaN row (or a masked one) is a
        missing observation."""
        k, o = len(rows), self.features - 1
        if z is None:
            return np.zeros((k, o)), np.ones(k, dtype=bool)
        masked = np.ma.getmaskarray(z) if isinstance(z, np.ma.MaskedArray) else None
        values = as_numbers(np.ma.filled(z, np.nan) if masked is not None else z,
                            "the observation", finite=False)
        if single and values.ndim <= 1:
            values = values.reshape(1, -1)
            masked = None if masked is None else masked.reshape(1, -1)
        if values.ndim == 1 and o == 1 and values.shape[0] == k:
            values = values[:, None]
        if values.shape != (k, o):
            raise InputError(f"an observation has {o} values" + (
                "" if single else f"; {k} tracks take shape ({k}, {o})")
                + f", got shape {values.shape}")
        nan = np.isnan(values)
        missing = nan.all(1) | (masked.all(1) if masked is not None else False)
        partial = nan.any(1) & ~missing
        if partial.any():
            raise InputError(f"track {self.tracks[rows[int(np.argmax(partial))]]!r}: an "
                             "observation is either whole or missing (all NaN), not partly "
                             "NaN")
        if not np.isfinite(values[~missing]).all():
            raise InputError("the observation contains infinite values")
        if np.abs(values[~missing]).max(initial=0.0) > np.finfo(np.float32).max:
            raise InputError("the observation has values beyond float32's range")
        return np.where(missing[:, None], 0.0, values), missing

    def _targets(self, at: object, rows: list[int], after: np.ndarray) -> np.ndarray | None:
        """The checked target times ``[K]`` (None for models without one)."""
        if not self.known_time:
            if at is not None:
                raise InputError("this model was trained without a target time: drop at=")
            return None
        if at is None:
            raise InputError("this model predicts at a given later time: pass at=T")
        at = self._times(at, rows, "at")
        late = ~(at > after)
        if late.any():
            i = int(np.argmax(late))
            raise InputError(f"track {self.tracks[rows[i]]!r}: at={at[i]} must be later than "
                             f"its last observation (t = {after[i]})")
        return at

    # --- beliefs -------------------------------------------------------------------------
    def _belief(self, vector: Tensor, single: bool) -> Belief:
        return Belief(ModelSource(self.model, vector, head=self._distribution), single=single,
                      samples=self.samples)

    def _current(self, rows: list[int], single: bool, at: np.ndarray | None,
                 histories: list[tuple[list, list]] | None = None,
                 updated: tuple[list[int], Tensor, Tensor] | None = None) -> Belief:
        """The belief given each row's history; ``histories`` (windowed models) or
        ``updated = (positions, embeddings, last points)`` (recurrent ones) stand in for
        the stored ones of the rows being updated."""
        if self.recurrent:
            index = torch.tensor(rows, device=self.device)
            embedding, last = self._embedding[index], self._last[index]
            if updated is not None:
                positions = torch.tensor(updated[0], device=self.device)
                embedding = embedding.index_copy(0, positions, updated[1])
                last = last.index_copy(0, positions, updated[2])
            return self._belief(self.model.context_vector(embedding, self._query(at), last),
                                single)
        parts = histories or [self._histories[r] for r in rows]
        pairs = [(np.array(times, dtype=np.float64), np.stack(list(obs))) for times, obs in parts]
        if single:
            return self.estimator.belief(*pairs[0], at=None if at is None else float(at[0]),
                                         samples=self.samples)
        return self.estimator.beliefs(pairs, at=None if at is None else list(at),
                                      samples=self.samples)

    def belief(self, track: object = None, at: object = None) -> Belief:
        """The latest belief of ``track`` (a name, a list, None: all) given its history.

        Raises:
            InputError: an unknown track, or one with no observation yet.
        """
        rows, single = self._select(track)
        self._require_history(rows)
        return self._current(rows, single, self._targets(at, rows, self._seen[rows]))

    def predict(self, t: object, track: object = None) -> Belief:
        """The belief over the state at time ``t`` (one number, or one per track) without a
        new observation: for models trained with a target time (``--known-time``), which
        predict the state at any later time. The filter is unchanged.

        Raises:
            InputError: a model without a target time (it predicts the next observation's
                state, or the current one: see ``belief()``), an unknown track, one with no
                observation yet, or ``t`` not after a track's last observation.
        """
        if not self.known_time:
            raise InputError(f"predict(t) needs a model trained with a target time "
                             f"(--known-time); this {self.estimator.task.kind} model "
                             "predicts " + ("the current state" if
                                            self.estimator.task.target_at_last_observation else
                                            "the next observation's state at an unknown "
                                            "time") + ": use belief() for it")
        rows, single = self._select(track)
        self._require_history(rows)
        return self._current(rows, single, self._targets(t, rows, self._seen[rows]))

    def _require_history(self, rows: list[int]) -> None:
        empty = [self.tracks[r] for r in rows if int(self._count[r]) == 0]
        if empty:
            raise InputError(f"track {empty[0]!r} has no observation yet: its belief needs "
                             "one (update it first)")

    @torch.no_grad()
    def update(self, t: object, z: object = None, at: object = None, track: object = None
               ) -> Belief:
        """Add one observation at time ``t`` to each of ``track``'s tracks (a name, a list;
        None: every track) and return their beliefs given the history so far.

        For the history task this is the belief over the next kept point (the filter
        task: over the current state). ``z`` is one observation ``[O]`` for one track, or
        ``[K, O]`` for K; ``None``, a row of NaN or a masked row is a missing observation
        (the track's history stays as it is, its clock moves on). ``t`` and ``at`` (the
        target time, for ``known_time`` models) are one number or one per track. An update
        that raises leaves every track as it was.

        Returns:
            A belief with batch shape ``[]`` (one track) or ``[K]``.

        Raises:
            InputError: an unknown track; a bad time, observation or ``at``; a time not
                after a track's last update; or a missing observation for a track with
                none yet.
        """
        rows, single = self._select(track)
        if single:
            as_numbers(t, "t", ndim=0, finite=False)  # one track: one time
        times = self._times(t, rows)
        if not np.isfinite(times).all():
            raise InputError("t contains NaN or infinite values")
        clock = self._clock[rows]
        early = clock >= times
        if early.any():
            i = int(np.argmax(early))
            raise InputError(f"track {self.tracks[rows[i]]!r}: times must strictly increase: "
                             f"got t = {times[i]} after t = {clock[i]}")
        values, missing = self._observations(z, rows, single)
        counts = self._count[rows]
        never = missing & (counts == 0)
        if never.any():
            raise InputError(f"track {self.tracks[rows[int(np.argmax(never))]]!r} has no "
                             "observation yet: its first update needs one")
        last = np.where(missing, self._seen[rows], times)
        at = self._targets(at, rows, last)
        observed = [i for i in range(len(rows)) if not missing[i]]
        if self.recurrent:
            belief = self._update_recurrent(rows, single, times, values, observed, at)
        else:
            belief = self._update_windows(rows, single, times, values, observed, at)
        self._clock[rows] = times
        if observed:
            picked = [rows[i] for i in observed]
            self._count[picked] += 1
            self._seen[picked] = times[observed]
        return belief

    def _update_recurrent(self, rows: list[int], single: bool, times: np.ndarray,
                          values: np.ndarray, observed: list[int], at: np.ndarray | None
                          ) -> Belief:
        if not observed:
            return self._current(rows, single, at)
        picked = [rows[i] for i in observed]
        points = np.concatenate([values[observed], times[observed, None]], axis=1)
        point = torch.as_tensor(points, dtype=self.dtype, device=self.device)
        first = torch.as_tensor(self._count[picked] == 0, device=self.device)
        if len(picked) == len(self.tracks) and picked == list(range(len(self.tracks))):
            # every track, in order (one track, or all at once): no gathering
            embedding, hidden = self._step(point, self._hidden, self._last, first)
            query = self._query(at)
            belief = self._belief(self.model.context_vector(embedding, query, point), single)
            self._hidden, self._last, self._embedding = hidden, point, embedding
            return belief
        index = torch.tensor(picked, device=self.device)
        hidden = _map(self._hidden, lambda h: h.index_select(-2, index))
        embedding, hidden = self._step(point, hidden, self._last[index], first)
        belief = self._current(rows, single, at, updated=(observed, embedding, point))
        # every check has passed: change the state now
        _assign(self._hidden, index, hidden)
        self._last[index] = point
        self._embedding[index] = embedding
        return belief

    def _query(self, at: np.ndarray | None) -> Tensor | None:
        """Checked target times ``[K, 1]`` on the device (None for models without one)."""
        if at is None:
            return None
        query = torch.as_tensor(at, dtype=self.dtype, device=self.device)[:, None]
        check_range(query, *self.model.input_spec.query_range, "at (the target time)")
        return query

    def _update_windows(self, rows: list[int], single: bool, times: np.ndarray,
                        values: np.ndarray, observed: list[int], at: np.ndarray | None
                        ) -> Belief:
        histories = []
        for i, row in enumerate(rows):
            kept_times, kept_obs = self._histories[row]
            new_times, new_obs = [*kept_times], [*kept_obs]
            if i in observed:
                new_times.append(float(times[i]))
                new_obs.append(values[i].copy())
            if self.kept is not None:
                new_times, new_obs = new_times[-self.kept:], new_obs[-self.kept:]
            histories.append((new_times, new_obs))
        belief = self._current(rows, single, at, histories=histories)
        for i in observed:
            kept_times, kept_obs = self._histories[rows[i]]
            kept_times.append(float(times[i]))
            kept_obs.append(values[i].copy())
        return belief

    # --- saving and restoring ---------------------------------------------------------------
    def fingerprint(self) -> str:
        """A digest of the model this filter serves (its configuration and weights)."""
        return content_digest(self.model.checkpoint())

    def state_dict(self) -> dict:
        """Every track's state as plain data (tensors, lists, numbers): ``torch.save`` it,
        and ``load_state_dict`` it into a filter of the same model after a restart (it
        loads with ``torch.load(..., weights_only=True)``)."""
        state = {"format": STATE_FORMAT, "version": STATE_VERSION,
                 "model": self.fingerprint(), "recurrent": self.recurrent, "kept": self.kept,
                 "tracks": list(self.tracks), "clock": torch.as_tensor(self._clock.copy()),
                 "seen": torch.as_tensor(self._seen.copy()),
                 "count": torch.as_tensor(self._count.copy())}
        if self.recurrent:
            state.update(hidden=[h.detach().cpu().clone() for h in _flat(self._hidden)],
                         last=self._last.cpu().clone(), embedding=self._embedding.cpu().clone())
        else:
            state["times"] = [torch.tensor(list(t), dtype=torch.float64)
                              for t, _ in self._histories]
            state["observations"] = [torch.as_tensor(np.array(list(o)).reshape(
                len(o), self.features - 1), dtype=torch.float64) for _, o in self._histories]
        return state

    def load_state_dict(self, state: dict) -> None:
        """Restore the tracks from ``state_dict()`` output (of a filter of the same model).

        Every field is checked before the filter changes: the model's fingerprint, unique
        track names (at most ``MAX_TRACKS``), non-negative counts, finite times consistent
        with them (``seen <= clock``; NaN for a track with no observation), and this model's
        shapes, dtypes and finite values for the recurrent state or the kept histories.

        Raises:
            InputError: not a streaming filter's state, another version, another model,
                another kind of filter, or a field missing or corrupt (named); the filter is
                unchanged.
        """
        if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
            raise InputError("not a streaming filter's state (state_dict() output)")
        if state.get("version") != STATE_VERSION:
            raise InputError(f"a streaming state of version {state.get('version')}; this "
                             f"flowbelief reads version {STATE_VERSION}")
        mine = self.fingerprint()
        if state.get("model") != mine:
            raise InputError(f"this state is of a filter of another model (model "
                             f"{str(state.get('model'))[:12]}, this filter's {mine[:12]}: "
                             "their weights or configuration differ)")
        if state.get("recurrent") != self.recurrent or state.get("kept") != self.kept:
            raise InputError("this state is of another kind of filter (recurrent or "
                             "windowed, another max_history)")
        tracks = _track_names(_field(state, "tracks"), MAX_TRACKS, 0, "the state's tracks")
        n = len(tracks)
        count = _tensor(state, "count", (n,), floating=False).numpy().astype(np.int64)
        clock = _tensor(state, "clock", (n,)).double().numpy().copy()
        seen = _tensor(state, "seen", (n,)).double().numpy().copy()
        _check_clocks(tracks, count, clock, seen)
        if self.recurrent:
            hidden, last, embedding = self._recurrent_state(state, tracks, count, seen)
            histories = [(deque(maxlen=self.kept), deque(maxlen=self.kept)) for _ in tracks]
        else:
            histories = self._window_state(state, tracks, count, seen)
        # every field has passed its checks: change the filter now
        self.tracks, self._rows = tracks, {name: i for i, name in enumerate(tracks)}
        self._clock, self._count, self._seen, self._histories = clock, count, seen, histories
        if self.recurrent:
            self._hidden, self._last, self._embedding = hidden, last, embedding

    def _recurrent_state(self, state: dict, tracks: list, count: np.ndarray,
                         seen: np.ndarray) -> tuple[object, Tensor, Tensor]:
        """The checked ``(hidden, last, embedding)`` of a recurrent filter's state: this
        model's shapes, finite, the zero state for tracks with no observation, each last
        point at its track's ``seen`` time and within the model's range."""
        n = len(tracks)
        like = self.model.zero_state(n, self._last)
        expected = _flat(like)
        given = _field(state, "hidden")
        if not isinstance(given, list | tuple) or len(given) != len(expected):
            raise InputError(f"a corrupt streaming state: 'hidden' must be a list of "
                             f"{len(expected)} tensor(s) (this model's recurrent state), got "
                             f"{_describe(given)}")
        flat = [self._on_device(_checked(value, f"hidden[{i}]", tuple(zero.shape)))
                for i, (value, zero) in enumerate(zip(given, expected, strict=True))]
        empty = torch.as_tensor(count == 0, device=self.device)
        for i, (value, zero) in enumerate(zip(flat, expected, strict=True)):
            differs = (value != zero).transpose(-2, 0).reshape(n, -1).any(1) & empty
            if differs.any():
                raise InputError(f"a corrupt streaming state: 'hidden[{i}]' of track "
                                 f"{tracks[int(differs.nonzero()[0])]!r}, which has no "
                                 "observation, is not the model's initial state")
        last = self._on_device(_tensor(state, "last", (n, self.features)))
        embedding = self._on_device(_tensor(state, "embedding",
                                            (n, self._embedding.shape[1])))
        observed = torch.as_tensor(count > 0, device=self.device)
        times = torch.as_tensor(seen, device=self.device).to(self.dtype)
        wrong = observed & (last[:, -1] != times)
        if wrong.any():
            i = int(wrong.nonzero()[0])
            raise InputError(f"a corrupt streaming state: 'last' of track {tracks[i]!r} is a "
                             f"point at t = {float(last[i, -1])}, not at its last "
                             f"observation's time 'seen' ({seen[i]})")
        check_range(last[observed], *self.model.input_spec.context_range,
                    "the streaming state's 'last' point")
        return _unflat(like, flat), last, embedding

    def _window_state(self, state: dict, tracks: list, count: np.ndarray, seen: np.ndarray
                      ) -> list[tuple[deque, deque]]:
        """The checked kept histories of a windowed filter's state: as many points as the
        count and the window give, finite, at increasing times ending at ``seen``."""
        n, o = len(tracks), self.features - 1
        all_times, all_obs = _field(state, "times"), _field(state, "observations")
        for name, value in (("times", all_times), ("observations", all_obs)):
            if not isinstance(value, list | tuple) or len(value) != n:
                raise InputError(f"a corrupt streaming state: '{name}' must be a list of "
                                 f"{n} tensors (one per track), got {_describe(value)}")
        histories = []
        for i, name in enumerate(tracks):
            kept = int(count[i]) if self.kept is None else min(int(count[i]), self.kept)
            times = _checked(all_times[i], f"times[{i}]", None).double().reshape(-1)
            if times.numel() != kept:
                raise InputError(f"a corrupt streaming state: 'times[{i}]' holds "
                                 f"{times.numel()} times; track {name!r} has count "
                                 f"{int(count[i])}" + ("" if self.kept is None else
                                                       f" and the filter keeps {self.kept}")
                                 + f", so it keeps {kept}")
            if kept and not (bool((times.diff() > 0).all()) and float(times[-1]) == seen[i]):
                raise InputError(f"a corrupt streaming state: 'times[{i}]' of track {name!r} "
                                 "must increase strictly and end at its last observation's "
                                 f"time 'seen' ({seen[i]})")
            observations = _checked(all_obs[i], f"observations[{i}]", (kept, o)).double()
            if kept and observations.abs().max().item() > FLOAT32_MAX:
                raise InputError(f"a corrupt streaming state: 'observations[{i}]' has values "
                                 "beyond float32's range")
            histories.append((deque(times.tolist(), maxlen=self.kept),
                              deque(observations.numpy().copy(), maxlen=self.kept)))
        return histories

    def _on_device(self, tensor: Tensor) -> Tensor:
        return tensor.to(device=self.device, dtype=self.dtype)


# --- checks of names and of a saved state ---------------------------------------------------
def _track_names(tracks: object, room: int, held: int, what: str = "tracks") -> list:
    """``tracks`` as a checked list of unique names, at most ``room`` of them (read no
    further than that: a long range or an endless generator is refused, not listed)."""
    if isinstance(tracks, str | bytes) or not hasattr(tracks, "__iter__"):
        raise InputError(f"{what} must be a count or a list of names, got {_describe(tracks)}")
    size = len(tracks) if hasattr(tracks, "__len__") else None
    names = list(itertools.islice(tracks, room + 1)) if size is None or size <= room else None
    if names is None or len(names) > room:
        asked = f"{size:,}" if size is not None else f"more than the {room:,} that fit"
        raise InputError(f"too many tracks: a filter holds at most {MAX_TRACKS:,} tracks "
                         f"(it has {held:,}; {what} would add {asked})")
    for name in names:
        if isinstance(name, bool) or not isinstance(name, numbers.Integral | str):
            raise InputError(f"{what}: a track's name must be an integer or a string, got "
                             f"{name!r}")
    if len(set(names)) != len(names):
        raise InputError(f"{what}: track names must be unique (a name is repeated or taken)")
    return names


def _describe(value: object) -> str:
    """A short account of an unexpected value (its type, and its length where it has one)."""
    size = f" of length {len(value)}" if isinstance(value, list | tuple) else ""
    return f"{type(value).__name__}{size}"


def _field(state: dict, name: str) -> object:
    if name not in state:
        raise InputError(f"a corrupt streaming state: it has no '{name}' field")
    return state[name]


def _tensor(state: dict, name: str, shape: tuple[int, ...], floating: bool = True) -> Tensor:
    """The state's field ``name``: a real tensor of ``shape`` (floating or integer)."""
    return _checked(_field(state, name), name, shape, floating)


def _checked(value: object, name: str, shape: tuple[int, ...] | None,
             floating: bool = True) -> Tensor:
    """``value`` as a tensor of ``shape`` (any, for None) of floating-point (finite) or
    integer numbers; an InputError naming the field otherwise."""
    kind = "floating-point" if floating else "integer"
    if not isinstance(value, Tensor):
        raise InputError(f"a corrupt streaming state: '{name}' must be a tensor of {kind} "
                         f"numbers, got {_describe(value)}")
    integer = not (value.is_floating_point() or value.is_complex() or value.dtype == torch.bool)
    if value.is_floating_point() != floating or (not floating and not integer):
        raise InputError(f"a corrupt streaming state: '{name}' must hold {kind} numbers, got "
                         f"a {str(value.dtype).replace('torch.', '')} tensor")
    if shape is not None and tuple(value.shape) != tuple(shape):
        raise InputError(f"a corrupt streaming state: '{name}' has shape {list(value.shape)}, "
                         f"this filter's is {list(shape)}")
    value = value.detach().cpu()
    if floating and name not in ("clock", "seen") and not bool(torch.isfinite(value).all()):
        raise InputError(f"a corrupt streaming state: '{name}' holds NaN or infinite values")
    return value


def _check_clocks(tracks: list, count: np.ndarray, clock: np.ndarray, seen: np.ndarray
                  ) -> None:
    """The counts are non-negative; a track with observations has finite times ``seen <=
    clock``, one without has neither (NaN)."""
    if (count < 0).any():
        i = int(np.argmax(count < 0))
        raise InputError(f"a corrupt streaming state: 'count' of track {tracks[i]!r} is "
                         f"{count[i]} (a negative count)")
    observed = count > 0
    for name, values in (("clock", clock), ("seen", seen)):
        bad = np.where(observed, ~np.isfinite(values), ~np.isnan(values))
        if bad.any():
            i = int(np.argmax(bad))  # the first bad track, and what is wrong with it
            why = "a time that is not finite" if observed[i] else \
                "a time, but no observation (its count is 0)"
            raise InputError(f"a corrupt streaming state: '{name}' of track {tracks[i]!r} is "
                             f"{values[i]} ({why})")
    late = observed & (seen > clock)
    if late.any():
        i = int(np.argmax(late))
        raise InputError(f"a corrupt streaming state: 'seen' of track {tracks[i]!r} "
                         f"({seen[i]}) is after its 'clock' ({clock[i]})")


# --- the conditioner's state: a tensor or a tuple of tensors, batch axis -2 --------------
def _flat(state: object) -> list[Tensor]:
    return list(state) if isinstance(state, tuple) else [state]


def _unflat(like: object, flat: list[Tensor]) -> object:
    return tuple(flat) if isinstance(like, tuple) else flat[0]


def _map(state: object, fn: object) -> object:
    return _unflat(state, [fn(h) for h in _flat(state)])


def _map2(a: object, b: object, fn: object) -> object:
    return _unflat(a, [fn(x, y) for x, y in zip(_flat(a), _flat(b), strict=True)])


def _assign(state: object, index: Tensor, values: object) -> None:
    """``state[..., index, :] = values`` in place, for each tensor of the state."""
    for target, value in zip(_flat(state), _flat(values), strict=True):
        target.index_copy_(target.ndim - 2, index, value)
