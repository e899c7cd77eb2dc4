"""The scores of one evaluation as a typed, frozen object: ``Scores``.

``scoring.score`` and ``runs.pipeline.evaluate_run`` give a flat dict (``log_likelihood``,
``log_likelihood_se``, ``coverage``, ``energy_score``, ..., the JSON of ``evaluation.json``);
``Scores.from_dict`` reads it into blocks of frozen dataclasses and ``to_dict`` gives it
back, key for key and in the same order (``Scores.from_dict(d).to_dict() == d`` for every
dict that scoring writes now or wrote before; a block that a dict lacks is ``None`` and left
out again; values are kept as they are, ints as ints, floats unrounded). A malformed dict
(a key missing, unknown, or of the wrong type) raises ``ScoresError`` naming the key.

How fields map to keys: a field's key is its name (or its ``key`` metadata); an
``Estimate`` field ``x`` holds the keys ``x`` and ``x_se``, a ``Spread`` field ``x`` the
keys ``x_mean`` and ``x_std``; an inline block (``Forecast``, ``Trajectory``, ``Temporal``,
``RunInfo``) lies in the enclosing dict, any other block (``Coverage``, ``Calibration``,
``Settings``, ``Paired``, the rows) under its key.

Each metric field carries its ``label``, ``unit`` and whether ``higher`` is better, and how
the evaluation's text table shows it (``order``: its place; ``row``, ``text``: templates;
see ``render_scores``) and how ``reproduce`` summarizes it over seeds (``seeds``), so that a
new metric is one field with its metadata (see ``metric``).
"""

from __future__ import annotations

__all__ = [
    "Block",
    "Calibration",
    "Coverage",
    "Estimate",
    "Forecast",
    "HorizonRow",
    "Paired",
    "RunInfo",
    "Sbc",
    "SbcDimension",
    "Scores",
    "ScoresError",
    "Settings",
    "Slot",
    "Spread",
    "StepRow",
    "Tarp",
    "Temporal",
    "Trajectory",
    "as_scores",
    "metric",
    "slots",
    "summary_keys",
]

import copy
import dataclasses
import functools
import numbers
import types
import typing
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, Self


class ScoresError(ValueError):
    """A score dict that is not one: a key missing, unknown or of the wrong type (named)."""


def metric(label: str = "", unit: str = "", higher: bool | None = None, *,
           key: str | None = None, optional: bool = False, nullable: bool = False,
           order: int | None = None, row: str | None = None, text: str | None = None,
           shown: str = "always", seeds: str | tuple[str | None, str | None] | None = None,
           column: tuple[str, int] | None = None, table: str | None = None) -> Any:  # noqa: ANN401 - a dataclass field
    """A score field with its metadata.

    Args:
        label, unit, higher: what the number is, its unit, whether higher is better
            (``None``: neither, e.g. coverage, which should be nominal).
        key: its key in the score dict (default: the field's name).
        optional: the key may be absent (the field is then ``None``, and left out again).
        nullable: the key is always there, its value may be ``null``.
        order: its place in the text table (``render_scores``); fields of one ``order``
            share a row, joined by `` / ``; without it, the field is not shown.
        row, text: the row's label and value as ``str.format`` templates of the score dict's
            keys, ``bound`` and ``with_conditioner`` (see ``render_scores``), and ``value``
            (``mean``, ``se`` / ``std`` for an estimate; ``level`` for a coverage row);
            default: the label (with its unit in brackets) and ``{value:.4f}`` /
            ``{mean:.4f} +- {se:.4f}``.
        shown: ``"always"``, or ``"nonzero"``: only where the value is not 0.
        seeds: how ``reproduce`` summarizes it over seeds: ``"mean"`` (with its seed
            spread), ``"first"`` (the first seed's); an estimate takes a pair, for its mean
            and its standard error (``("mean", "first")``); a coverage ``"mean"`` per level.
        column, table: a row field's column in its table (``(header, width)``; ``text``
            formats the cell); a field of rows: its table's heading.
    """
    meta = {"label": label, "unit": unit, "higher": higher, "key": key,
            "nullable": nullable, "order": order, "row": row, "text": text, "shown": shown,
            "seeds": seeds, "column": column, "table": table}
    if optional:
        return field(default=None, metadata=meta)
    return field(metadata=meta)


@dataclass(frozen=True)
class Estimate:
    """A mean with its standard error: keys ``NAME`` and ``NAME_se``."""

    SUFFIXES: ClassVar[tuple[str, str]] = ("", "_se")
    mean: float
    se: float

    def parts(self) -> dict[str, float]:
        """``{"mean", "se"}``, for templates."""
        return {"mean": self.mean, "se": self.se}


@dataclass(frozen=True)
class Spread:
    """A mean with its spread over repeated draws: keys ``NAME_mean`` and ``NAME_std``."""

    SUFFIXES: ClassVar[tuple[str, str]] = ("_mean", "_std")
    mean: float
    std: float

    def parts(self) -> dict[str, float]:
        """``{"mean", "std"}``, for templates."""
        return {"mean": self.mean, "std": self.std}


PAIRS = (Estimate, Spread)


@dataclass(frozen=True)
class Slot:
    """One field of a block, resolved: its ``name``, ``key``, value ``kind`` (a scalar type,
    ``Estimate``, ``Spread``, a ``Block``, ``tuple`` of ``item``, or ``dict``), whether its
    key may be absent (``optional``) or its value ``null`` (``nullable``), and its metadata."""

    name: str
    key: str
    kind: type
    item: type | None
    optional: bool
    nullable: bool
    meta: Mapping[str, Any]

    def keys(self) -> tuple[str, ...]:
        """The keys of the enclosing dict that this field holds (an inline block's: all of
        its own)."""
        if self.kind in PAIRS:
            return tuple(self.key + suffix for suffix in self.kind.SUFFIXES)
        if _inline(self.kind):
            return self.kind.own_keys()
        return (self.key,)


def _inline(kind: type) -> bool:
    return isinstance(kind, type) and issubclass(kind, Block) and kind.INLINE


def _unwrap(hint: Any) -> tuple[Any, bool]:  # noqa: ANN401 - a type hint
    """``X | None`` as ``(X, True)``; ``X`` as ``(X, False)``."""
    if typing.get_origin(hint) in (types.UnionType, typing.Union):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(args) != 1:
            raise TypeError(f"a score field is one type or None, got {hint}")
        return args[0], True
    return hint, False


@functools.cache
def slots(cls: type) -> tuple[Slot, ...]:
    """The fields of the block class ``cls``, resolved (its keys checked to be unique)."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        hint, none = _unwrap(hints[f.name])
        origin = typing.get_origin(hint)
        kind, item = hint, None
        if origin is tuple:
            kind, item = tuple, typing.get_args(hint)[0]
        elif origin is dict or hint is dict:
            kind = dict
        meta = f.metadata
        out.append(Slot(f.name, meta.get("key") or f.name, kind, item,
                        none and not meta.get("nullable"), bool(meta.get("nullable")), meta))
    keys = [k for s in out for k in s.keys()]
    if len(set(keys)) != len(keys):
        twice = sorted({k for k in keys if keys.count(k) > 1})
        raise TypeError(f"{cls.__name__}: keys held by two fields: {twice}")
    return tuple(out)


def _at(where: str, key: str) -> str:
    return f"{where}.{key}" if where else key


def _missing(where: str, key: str) -> ScoresError:
    return ScoresError(f"scores: missing key {_at(where, key)!r}")


def _check(kind: type, value: object, path: str) -> object:
    """``value`` unchanged if it is of the scalar ``kind``, else a ``ScoresError``."""
    if kind is float:
        good = isinstance(value, numbers.Real) and not isinstance(value, bool)
        what = "a number"
    elif kind is int:
        good = isinstance(value, numbers.Integral) and not isinstance(value, bool)
        what = "an integer"
    elif kind is bool:
        good, what = isinstance(value, bool), "true or false"
    elif kind is str:
        good, what = isinstance(value, str), "a string"
    else:
        raise TypeError(f"scores: {path}: no reader for {kind}")
    if not good:
        shown = repr(value) if len(repr(value)) <= 60 else type(value).__name__
        raise ScoresError(f"scores: {path!r} must be {what}, got {shown}")
    return value


def _read(kind: type, item: type | None, value: object, path: str) -> object:
    """A value of ``kind`` from its JSON form at ``path``."""
    if isinstance(kind, type) and issubclass(kind, Block):
        return kind.from_dict(value, path)
    if kind is tuple:
        if not isinstance(value, list | tuple):
            raise ScoresError(f"scores: {path!r} must be a list, got {type(value).__name__}")
        return tuple(_read(item, None, v, f"{path}[{i}]") for i, v in enumerate(value))
    if kind is dict:
        if not isinstance(value, Mapping):
            raise ScoresError(f"scores: {path!r} must be a mapping, got "
                              f"{type(value).__name__}")
        return copy.deepcopy(dict(value))
    return _check(kind, value, path)


def _take(slot: Slot, data: Mapping, where: str, used: set[str]) -> object:
    """The field ``slot``'s value from ``data`` (the enclosing dict); marks its keys used."""
    keys = slot.keys()
    if slot.kind in PAIRS or _inline(slot.kind):
        if not any(k in data for k in keys):
            if slot.optional:
                return None
            raise _missing(where, keys[0])
        if slot.kind in PAIRS:
            for k in keys:
                if k not in data:
                    raise _missing(where, k)
            used.update(keys)
            return slot.kind(*(_check(float, data[k], _at(where, k)) for k in keys))
        return slot.kind.take(data, where, used)
    if slot.key not in data:
        if slot.optional:
            return None
        raise _missing(where, slot.key)
    used.add(slot.key)
    value = data[slot.key]
    if value is None and slot.nullable:
        return None
    return _read(slot.kind, slot.item, value, _at(where, slot.key))


def _plain(value: object) -> object:
    """A field's value in its JSON form."""
    if isinstance(value, Block):
        return value.to_dict()
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return copy.deepcopy(value)
    return value


@dataclass(frozen=True, kw_only=True)
class Block:
    """Base of the score blocks (frozen dataclasses; see the module's docstring)."""

    INLINE: ClassVar[bool] = False  # its keys lie in the enclosing dict
    ABSENT: ClassVar[str] = ""  # a row's cell for a run of absent columns in its table

    @classmethod
    def own_keys(cls) -> tuple[str, ...]:
        """Every key this block holds (an inline block's, in the enclosing dict)."""
        return tuple(k for s in slots(cls) for k in s.keys())

    @classmethod
    def take(cls, data: Mapping, where: str, used: set[str]) -> Self:
        """The block from the keys of ``data`` it holds (marked in ``used``)."""
        return cls(**{s.name: _take(s, data, where, used) for s in slots(cls)})

    @classmethod
    def from_dict(cls, data: object, where: str = "") -> Self:
        """The block read from its dict.

        Raises:
            ScoresError: ``data`` is not a mapping, or a key is missing, unknown or of the
                wrong type (the message names it, with its path: ``by_horizon[2].n``).
        """
        if not isinstance(data, Mapping):
            raise ScoresError(f"scores: {where or 'the scores'!r} must be a mapping, got "
                              f"{type(data).__name__}")
        used: set[str] = set()
        block = cls.take(data, where, used)
        unknown = [k for k in data if k not in used]
        if unknown:
            raise ScoresError(f"scores: unknown key {_at(where, str(unknown[0]))!r}")
        return block

    def put(self, out: dict) -> None:
        """Write this block's keys into ``out``, in field order (absent fields left out)."""
        for s in slots(type(self)):
            value = getattr(self, s.name)
            if value is None:
                if s.nullable:
                    out[s.key] = None
                continue
            if s.kind in PAIRS:
                out.update(zip(s.keys(), value.parts().values(), strict=True))
            elif _inline(s.kind):
                value.put(out)
            else:
                out[s.key] = _plain(value)

    def to_dict(self) -> dict:
        """The block's dict (the JSON of ``evaluation.json`` for ``Scores``)."""
        out: dict = {}
        self.put(out)
        return out


def summary_keys(cls: type | None = None) -> dict[str, list[str]]:
    """The keys ``reproduce`` summarizes over seeds, by how (``seeds`` metadata):
    ``{"mean": [...], "first": [...], "levels": [...]}`` (``levels``: coverage blocks,
    averaged level by level), in field order, through the inline blocks of ``cls``
    (default ``Scores``)."""
    out: dict[str, list[str]] = {"mean": [], "first": [], "levels": []}
    for s in slots(Scores if cls is None else cls):
        how = s.meta.get("seeds")
        if _inline(s.kind):
            for name, keys in summary_keys(s.kind).items():
                out[name] += keys
        elif how is None:
            continue
        elif s.kind in PAIRS:
            for key, part in zip(s.keys(), how, strict=True):
                if part is not None:
                    out[part].append(key)
        else:
            out["levels" if s.kind is Coverage else how].append(s.key)
    return out


# --- the blocks ------------------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class Coverage(Block):
    """The fraction of targets inside the belief's HPD region at each nominal level."""

    p68: float = metric(key="0.68")
    p95: float = metric(key="0.95")
    p997: float = metric(key="0.997")

    def items(self) -> Iterator[tuple[str, float]]:
        """``(level, fraction)`` pairs: ``("0.68", 0.7)``, ..."""
        for s in slots(type(self)):
            yield s.key, getattr(self, s.name)


@dataclass(frozen=True, kw_only=True)
class Calibration(Block):
    """The calibration curve: ``observed`` coverage at each nominal level of ``levels``."""

    levels: tuple[float, ...] = metric()
    observed: tuple[float, ...] = metric()


@dataclass(frozen=True, kw_only=True)
class SbcDimension(Block):
    """The SBC of one flat target dimension (see ``calibration``): its rank histogram, the
    chi-square and KS p-values and their combination ``p``, ``ECDF(u) - u`` on the grid and
    its largest absolute value, whether it leaves the band, the verdict (``direction``:
    ``low`` / ``high`` where biased)."""

    dim: int = metric("dimension")
    histogram: tuple[int, ...] = metric("rank histogram")
    chi2_p: float = metric("chi-square p-value")
    ks_p: float = metric("KS p-value")
    p: float = metric("combined p-value")
    max_ecdf_deviation: float = metric("largest |ECDF(u) - u|")
    ecdf_difference: tuple[float, ...] = metric("ECDF(u) - u on the grid")
    outside_band: bool = metric("leaves the 0.95 band")
    mean_rank: float = metric("mean normalized rank")
    central_fraction: float = metric("normalized ranks in [0.25, 0.75]")
    verdict: str = metric("verdict")
    direction: str | None = metric("bias direction", nullable=True)


@dataclass(frozen=True, kw_only=True)
class Sbc(Block):
    """Simulation-based calibration of the sampled pairs' marginals (``calibration.sbc``):
    the histograms' expected counts and pointwise 0.95 band, the ECDF grid and its
    simultaneous 0.95 band, the worst dimension and the verdict, a row per dimension."""

    samples: int = metric("draws per pair")
    pairs: int = metric("pairs")
    bins: int = metric("histogram bins")
    level: float = metric("test level")
    expected: tuple[float, ...] = metric("expected counts")
    histogram_low: tuple[float, ...] = metric("0.95 band of a count, low")
    histogram_high: tuple[float, ...] = metric("0.95 band of a count, high")
    grid: tuple[float, ...] = metric("ECDF grid")
    band_lower: tuple[float, ...] = metric("ECDF(u) - u band, low")
    band_upper: tuple[float, ...] = metric("ECDF(u) - u band, high")
    worst_p: float = metric("worst p-value")
    worst_dim: int = metric("worst dimension")
    verdict: str = metric("verdict")
    direction: str | None = metric("bias direction", nullable=True)
    dimensions: tuple[SbcDimension, ...] = metric("by dimension")


@dataclass(frozen=True, kw_only=True)
class Tarp(Block):
    """TARP expected coverage of the sampled pairs (``calibration.tarp``): the curve and its
    0.95 band, the largest ``|ECP - alpha|``, its KS p-value and the verdict."""

    pairs: int = metric("pairs")
    level: float = metric("test level")
    alpha: tuple[float, ...] = metric("credibility levels")
    ecp: tuple[float, ...] = metric("expected coverage")
    band_lower: tuple[float, ...] = metric("ECP - alpha band, low")
    band_upper: tuple[float, ...] = metric("ECP - alpha band, high")
    max_deviation: float = metric("largest |ECP - alpha|")
    ks_p: float = metric("KS p-value")
    outside_band: bool = metric("leaves the 0.95 band")
    verdict: str = metric("verdict")


@dataclass(frozen=True, kw_only=True)
class StepRow(Block):
    """One step ahead of a trajectory forecast (``by_step``)."""

    step: int = metric("step", column=("step", 5), text="{value:>5}")
    displacement_mean: float = metric("mean path error", "m", False,
                                      column=("mean path error", 16), text="{value:>16.3f}")
    min_displacement_20: float = metric("best of 20 displacement", "m", False,
                                        column=("best of 20", 11), text="{value:>11.3f}")
    kde_nll: float = metric("KDE NLL", "nats", False, column=("KDE NLL", 8),
                            text="{value:>8.3f}")


@dataclass(frozen=True, kw_only=True)
class HorizonRow(Block):
    """The scores of the pairs of one time ahead of the last observation (``by_horizon``);
    the sampled ones are absent where none of its pairs was sampled."""

    ABSENT: ClassVar[str] = f"{'(none sampled)':>35}"  # the sampled columns' cell then
    ahead_s: str = metric("time ahead", "s", column=("ahead", 10), text="{value:>10}")
    n: int = metric("pairs", column=("pairs", 7), text="{value:>7}")
    log_likelihood: Estimate = metric("log-likelihood", "nats", True,
                                      column=("log-lik. (nats)", 20),
                                      text="{mean:>10.3f} +- {se:<6.3f}")
    n_sampled: int = metric("pairs sampled")
    coverage_95: float | None = metric("HPD coverage at 0.95", key="coverage_0.95",
                                       optional=True, column=("cov. 0.95", 9),
                                       text="{value:>9.3f}")
    energy_score: float | None = metric("energy score", "target units", False,
                                        optional=True, column=("energy", 8),
                                        text="{value:>8.3f}")
    rmse_mean: float | None = metric("RMSE of the mean", "target units", False,
                                     optional=True, column=("RMSE", 8), text="{value:>8.3f}")
    min_fde_20: float | None = metric("minFDE, best of 20", "target units", False,
                                      optional=True, column=("minFDE20", 8),
                                      text="{value:>8.3f}")


@dataclass(frozen=True, kw_only=True)
class Forecast(Block):
    """The forecasting metrics from the belief's samples (the coverage's pairs)."""

    INLINE: ClassVar[bool] = True
    energy_score: Estimate = metric("energy score", "target units", False, order=80,
                                    row="energy score (lower is better)",
                                    seeds=("mean", None))
    min_ade_20: Estimate = metric("minADE, best of 20", "target units", False, order=100,
                                  row="minADE / minFDE, best of 20", text="{mean:.4f}",
                                  seeds=("mean", "first"))
    min_fde_20: Estimate = metric("minFDE, best of 20", "target units", False, order=100,
                                  text="{mean:.4f}", seeds=("mean", "first"))
    sharpness_hpd95: Estimate = metric(
        "sharpness: mean 0.95 HPD volume", "sharpness_units", None, order=110,
        row="sharpness: mean 0.95 HPD volume ({sharpness_units})",
        text="{mean:.4g} +- {se:.2g}")
    rmse_mean: float = metric("RMSE of the mean", "target units", False, order=90,
                              row="RMSE of the mean / of the most likely sample")
    rmse_mode: float = metric("RMSE of the most likely sample", "target units", False,
                              order=90)
    sharpness_units: str = metric("the sharpness's unit")
    nonfinite_samples: float | None = metric(
        "non-finite samples", "fraction", False, optional=True, order=120, shown="nonzero",
        row="non-finite samples (replaced by finite draws of their belief)",
        text="{value:.2%}", seeds="mean")


@dataclass(frozen=True, kw_only=True)
class Trajectory(Block):
    """The trajectory task's scores of joint H-step paths (displacements in metres)."""

    INLINE: ClassVar[bool] = True
    ade_1: Estimate = metric("ADE of the mean path (K = 1)", "m", False, order=140,
                             row="ADE / FDE of the mean path (K = 1)", text="{mean:.4f}",
                             seeds=("mean", "first"))
    fde_1: Estimate = metric("FDE of the mean path (K = 1)", "m", False, order=140,
                             text="{mean:.4f}", seeds=("mean", "first"))
    ade_1_mode: Estimate = metric("ADE of the most likely sampled path", "m", False,
                                  order=150, row="ADE / FDE of the most likely sampled path",
                                  text="{mean:.4f}")
    fde_1_mode: Estimate = metric("FDE of the most likely sampled path", "m", False,
                                  order=150, text="{mean:.4f}")
    kde_nll: Estimate = metric("KDE NLL from samples", "nats per step", False, order=160,
                               seeds=("mean", "first"))
    final_coverage: Coverage = metric("final position's HPD coverage (KDE)", order=170,
                                      row="final position's HPD coverage at {level} (KDE)",
                                      text="{value:.3f}", seeds="mean")
    by_step: tuple[StepRow, ...] = metric("by step ahead", order=300,
                                          table="by step ahead:")
    log_likelihood_per_step: float = metric("log-likelihood per step", "nats", True,
                                            order=130,
                                            row="log-likelihood per step ({steps} steps, nats)",
                                            seeds="mean")
    steps: int = metric("steps", seeds="first")


@dataclass(frozen=True, kw_only=True)
class Temporal(Block):
    """The temporal task's scores at t = 13 s: log-likelihood and the kNN KL with its noise
    floor (data against data)."""

    INLINE: ClassVar[bool] = True
    log_likelihood_t13: Estimate = metric("log-likelihood at t = 13 s", "nats", True,
                                          order=200,
                                          row="log-likelihood at t = 13 s, physical",
                                          seeds=("mean", "first"))
    log_likelihood_t13_std: float = metric("log-likelihood at t = 13 s, standardized",
                                           "standardized", True, seeds="mean")
    n_t13: int = metric("targets at t = 13 s")
    kl_t13: Spread = metric("KL at t = 13 s", "nats", False, order=180,
                            row="KL at t = 13 s (mean +- std over draws)",
                            seeds=("mean", "first"))
    kl_noise_floor: Spread = metric("KL noise floor", "nats", None, order=190,
                                    row="KL noise floor (data vs data)",
                                    seeds=("mean", "first"))
    kl_points: int = metric("KL points each side")
    kl_draws: int = metric("KL draws")


@dataclass(frozen=True, kw_only=True)
class Settings(Block):
    """The evaluation's settings (``evaluate_run``'s arguments)."""

    seed: int = metric()
    kl_draws: int = metric()
    coverage_contexts: int = metric()
    coverage_samples: int = metric()
    max_pairs: int | None = metric(nullable=True)
    subset_seed: int | None = metric(nullable=True)


@dataclass(frozen=True, kw_only=True)
class RunInfo(Block):
    """What was scored: the data, the run's model, task and conditioner kinds, and (newer
    runs) the skipped trajectories, the data's fingerprint, the split and the settings."""

    INLINE: ClassVar[bool] = True
    data: str = metric("data", order=10)
    model: str = metric("model", order=20,
                        text="{value}{with_conditioner} on the {task} task")
    task: str = metric("task")
    conditioner: str = metric("conditioner")
    short_trajectories: int | None = metric(
        "trajectories too short for the task", optional=True, order=60, shown="nonzero",
        row="trajectories too short for the task (skipped)", text="{value} of {trajectories}")
    trajectories: int | None = metric("trajectories", optional=True)
    data_fingerprint: str | None = metric(optional=True)
    split: str | None = metric(optional=True)
    settings: Settings | None = metric(optional=True)


@dataclass(frozen=True, kw_only=True)
class Paired(Block):
    """``evaluate --against RUN``: this run's log-likelihood minus that one's on the same
    pairs (nats), its standard error clustered by trajectory."""

    run: str = metric("the other run")
    model: str = metric("its model")
    n: int = metric("pairs")
    log_likelihood: float = metric("its log-likelihood", "nats", True, order=210,
                                   row="against {run} ({model}), its log-likelihood (nats)")
    difference: Estimate = metric(
        "paired difference, this minus that", "nats", True, order=220,
        row="paired difference, this minus that (nats)",
        text="{mean:+.4f} +- {se:.4f} (SE clustered by trajectory, {n} pairs)")


@dataclass(frozen=True, kw_only=True)
class Scores(Block):
    """All scores of one estimator on held-out data (see the module's docstring).

    Attributes:
        n: targets scored.
        log_likelihood, log_likelihood_std: mean log-density of the targets (nats, and the
            training data's standardized units), with standard errors.
        log_likelihood_is_bound: the estimator's log-density is a lower bound (CVAE).
        coverage, coverage_contexts, calibration: HPD coverage on that many pairs, and the
            calibration curve.
        sbc, tarp: simulation-based calibration and TARP expected coverage of those pairs
            (``calibration``; absent in older evaluations).
        forecast, trajectory, by_horizon, temporal: the forecasting metrics, the trajectory
            task's, the history task's rows by time ahead, the temporal task's at 13 s.
        run, against, evaluation_file: what was scored, the paired comparison, the file.
        evaluation_time_s, model_fingerprint, test_fingerprint, training, train_time_s:
            what ``reproduce``, the ETH/UCY benchmark and ``benchmarks.defaults`` add.
    """

    n: int = metric("targets scored", order=30, seeds="first")
    log_likelihood: Estimate = metric("log-likelihood, physical", "nats", True, order=50,
                                      row="log-likelihood, physical (nats){bound}",
                                      seeds=("mean", "first"))
    log_likelihood_std: Estimate = metric("log-likelihood, standardized", "standardized",
                                          True, order=40,
                                          row="log-likelihood, standardized{bound}",
                                          seeds=("mean", "first"))
    log_likelihood_is_bound: bool = metric("the log-likelihood is a lower bound",
                                           seeds="first")
    coverage: Coverage = metric("HPD coverage", order=70, row="HPD coverage at {level} "
                                "(nominal)", text="{value:.3f}", seeds="mean")
    coverage_contexts: int = metric("pairs sampled for the coverage", seeds="first")
    calibration: Calibration = metric("calibration")
    sbc: Sbc | None = metric("SBC", optional=True, order=230)
    tarp: Tarp | None = metric("TARP", optional=True, order=240)
    forecast: Forecast | None = metric(optional=True)
    trajectory: Trajectory | None = metric(optional=True)
    by_horizon: tuple[HorizonRow, ...] | None = metric(
        "by time ahead", optional=True, order=310,
        table="by time ahead of the last observation (s):")
    temporal: Temporal | None = metric(optional=True)
    run: RunInfo | None = metric(optional=True)
    against: Paired | None = metric(optional=True)
    evaluation_file: str | None = metric(optional=True)
    evaluation_time_s: float | None = metric("scoring time", "s", optional=True)
    model_fingerprint: str | None = metric(optional=True)
    test_fingerprint: str | None = metric(optional=True)
    training: dict[str, Any] | None = metric(optional=True)  # the run's metrics.json
    train_time_s: float | None = metric("training time", "s", optional=True)


def as_scores(value: Scores | Mapping) -> Scores:
    """``value`` as ``Scores``: itself, or read from its dict (``Scores.from_dict``)."""
    return value if isinstance(value, Scores) else Scores.from_dict(value)
