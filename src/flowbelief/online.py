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

import math
import numbers
from collections import deque
from collections.abc import Hashable, Sequence
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor

from flowbelief.belief import Belief, ModelSource
from flowbelief.contract import Streaming
from flowbelief.files import content_digest
from flowbelief.validation import InputError, as_count, as_numbers, check_range

if TYPE_CHECKING:
    from flowbelief.runs.estimator import Estimator

STATE_FORMAT = "flowbelief-stream"
STATE_VERSION = 1


class StreamingFilter:
    """Streaming beliefs for one track or many: ``update``, ``predict``, ``belief``,
    ``reset``, ``state_dict`` / ``load_state_dict``.

    The model's weights are read once, when the filter is made: make a new one after
    training the model further. The filter computes on the estimator's device.

    Args:
        estimator: a loaded ``flowbelief.Estimator`` (history or filter task).
        tracks: the number of tracks (named 0 .. n-1) or their names (integers or strings).
        samples: Monte-Carlo size of each belief's ``mean``/``covariance_matrix``/HPD
            (computed lazily).
        max_history: for models that re-embed their history and were trained on whole
            histories: keep only this many latest points (bounded cost per update).
        compile: serve the beliefs' ``log_prob`` and ``sample`` through ``torch.compile``
            (recurrent flow models of the paper's affine family): their flow part runs
            about twice as fast, a whole update 15-30 % faster (measured, see the docs),
            after compiling once when the filter is made (16 s to two minutes, measured;
            it needs the C++ compiler torch.compile's CPU backend uses). Compiled beliefs
            carry no gradients.

    Raises:
        InputError: a temporal model, bad ``tracks``, ``samples`` or ``max_history``, or
            ``compile`` for a model it does not apply to.
        RuntimeError: ``compile`` where torch.compile does not work (no C++ compiler).
    """

    def __init__(self, estimator: Estimator, tracks: int | Sequence[Hashable] = 1,
                 samples: int = 1000, max_history: int | None = None,
                 compile: bool = False) -> None:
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
        self.known_time = bool(task.known_time)
        self.device = estimator.device
        if compile and not (self.recurrent and self.model.compilable):
            raise InputError("compile=True serves recurrent flow models of the affine family "
                             "(family 'maf', conditioner rnn, gru or lstm, no window); this "
                             "model is not one")
        if self.recurrent:
            self._distribution = (self.model.compiled_distribution(self.samples) if compile
                                  else self.model.frozen_distribution())
            self.dtype = self.model.context_loc.dtype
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
            self._hidden = self.model.conditioner.zero_state(0, like)
            self._last = like.new_zeros(0, self.features)
            self._embedding = like.new_zeros(0, self.model.conditioner.embedding_dim)
        self.add_tracks(range(as_count(tracks, "tracks")) if isinstance(tracks, numbers.Integral)
                        else tracks)

    # --- tracks --------------------------------------------------------------------------
    def add_tracks(self, tracks: Sequence[Hashable]) -> None:
        """Add new, empty tracks named ``tracks`` (integers or strings).

        Raises:
            InputError: a name that is not an integer or a string, or one already taken.
        """
        if isinstance(tracks, str | bytes) or not hasattr(tracks, "__iter__"):
            raise InputError(f"tracks must be a count or a list of names, got {tracks!r}")
        names = list(tracks)
        for name in names:
            if isinstance(name, bool) or not isinstance(name, numbers.Integral | str):
                raise InputError(f"a track's name must be an integer or a string, got {name!r}")
        if len(set(names)) != len(names) or any(name in self._rows for name in names):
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
            zeros = self.model.conditioner.zero_state(n, self._last)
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
            zeros = self.model.conditioner.zero_state(len(rows), self._last)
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

    def _last_times(self, rows: list[int]) -> np.ndarray:
        """The last observation's time per row (NaN where none)."""
        return self._seen[rows]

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
        return self._current(rows, single, self._targets(at, rows, self._last_times(rows)))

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
                                            self.estimator.task.kind == "filter" else
                                            "the next observation's state at an unknown "
                                            "time") + ": use belief() for it")
        rows, single = self._select(track)
        self._require_history(rows)
        return self._current(rows, single, self._targets(t, rows, self._last_times(rows)))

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
        last = np.where(missing, self._last_times(rows), times)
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
            embedding, hidden = self.model.step_batch(point, self._hidden, self._last, first)
            query = self._query(at)
            belief = self._belief(self.model.context_vector(embedding, query, point), single)
            self._hidden, self._last, self._embedding = hidden, point, embedding
            return belief
        index = torch.tensor(picked, device=self.device)
        hidden = _map(self._hidden, lambda h: h.index_select(-2, index))
        embedding, hidden = self.model.step_batch(point, hidden, self._last[index], first)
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
        check_range(query, self.model.query_loc, self.model.query_scale,
                    "at (the target time)")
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

        Raises:
            InputError: not a streaming filter's state, another version, another model or
                another kind of filter (the filter is unchanged).
        """
        if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
            raise InputError("not a streaming filter's state (state_dict() output)")
        if state.get("version") != STATE_VERSION:
            raise InputError(f"a streaming state of version {state.get('version')}; this "
                             f"flowbelief reads version {STATE_VERSION}")
        if state.get("model") != self.fingerprint():
            raise InputError("this state is of a filter of another model (its weights or "
                             "configuration differ)")
        if state.get("recurrent") != self.recurrent or state.get("kept") != self.kept:
            raise InputError("this state is of another kind of filter (recurrent or "
                             "windowed, another max_history)")
        tracks = list(state["tracks"])
        n = len(tracks)
        clock = torch.as_tensor(state["clock"], dtype=torch.float64).numpy().copy()
        count = torch.as_tensor(state["count"], dtype=torch.long).numpy().copy()
        seen = torch.as_tensor(state["seen"], dtype=torch.float64).numpy().copy()
        if clock.shape != (n,) or count.shape != (n,) or seen.shape != (n,):
            raise InputError("a corrupt streaming state (its sizes disagree)")
        histories = []
        if self.recurrent:
            like = self.model.conditioner.zero_state(n, self._last)
            flat = [torch.as_tensor(h).to(device=self.device, dtype=self.dtype)
                    for h in state["hidden"]]
            if [h.shape for h in flat] != [h.shape for h in _flat(like)]:
                raise InputError("a corrupt streaming state (its hidden state's shape)")
            hidden = _unflat(like, flat)
            last = torch.as_tensor(state["last"]).to(device=self.device, dtype=self.dtype)
            embedding = torch.as_tensor(state["embedding"]).to(device=self.device,
                                                                dtype=self.dtype)
            if last.shape != (n, self.features) or embedding.shape != (n, self._embedding
                                                                        .shape[1]):
                raise InputError("a corrupt streaming state (its sizes disagree)")
        for i in range(n):
            times = deque(maxlen=self.kept)
            observations = deque(maxlen=self.kept)
            if not self.recurrent:
                times.extend(float(v) for v in state["times"][i])
                observations.extend(np.asarray(state["observations"][i], dtype=np.float64))
            histories.append((times, observations))
        self.tracks, self._rows = tracks, {name: i for i, name in enumerate(tracks)}
        self._clock, self._count, self._seen, self._histories = clock, count, seen, histories
        if self.recurrent:
            self._hidden, self._last, self._embedding = hidden, last, embedding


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
