"""The base of every task kind: what to predict from what.

A task kind is a frozen dataclass subclass of ``TaskConfig`` holding its own options and
the hooks the rest of flowbelief calls instead of testing the kind's name: how its pairs
are built (``pairs``), what the target is (``target_columns``, ``event_shape``,
``describe``), when its time is known (``known_time``, ``seconds_ahead``,
``target_at_last_observation``, ``joint_steps``, ``time_unknown``), how it is scored
(``scored_by_time_ahead``, ``kl_time``) and what a learned model conditions it with by
default (``default_conditioner``). The kinds are registered by name in
``flowbelief.tasks.registry``; ``TaskConfig(kind="history", window=5)`` builds the
registered class of ``kind`` (as ``pathlib.Path(...)`` builds a ``PosixPath``).

The flat form: the options of the built-in kinds (``known_time``, ``min_time``,
``horizon``, ``horizon_seconds``, ``horizon_tolerance``, ``steps``, ``step_seconds``) are
fields of every kind, in one order, so that run files, run keys and ``to_dict`` keep the
form they had when ``TaskConfig`` was one flat class. A kind that lacks one holds it at its
default (not settable: ``init=False``); given to the constructor, such an option is
accepted at its default and refused, naming the option and the kind, otherwise.
"""

from __future__ import annotations

__all__ = ["KINDS", "SIMULATED_UNITS", "TargetDescription", "TaskConfig", "TaskKind",
           "UnknownTask", "kind"]

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from flowbelief.angles import circular_dims
from flowbelief.data.trajectories import TrajectoryDataset
from flowbelief.schema import from_dict
from flowbelief.tasks.pairs import Pairs

KINDS: dict[str, type[TaskConfig]] = {}  # name -> kind; flowbelief.tasks.registry fills it

# the units of the simulator's columns (imported data's are the user's, unknown here)
SIMULATED_UNITS = {"x": "m", "y": "m", "theta": "rad", "v": "m/s", "phi": "rad", "psi": "",
                   "obs_x": "m", "obs_y": "m"}


class UnknownTask(ValueError):
    """A task kind that is not registered (the message names the known ones)."""


def kind(name: object) -> type[TaskConfig]:
    """The registered task kind called ``name``.

    Raises:
        UnknownTask: no such kind (the known ones are named).
    """
    if not isinstance(name, str) or name not in KINDS:
        raise UnknownTask(f"unknown task {name!r}; expected one of {tuple(KINDS)}")
    return KINDS[name]


@dataclass(frozen=True)
class TargetDescription:
    """What each of a target's values is (per step of a joint target).

    Attributes:
        names: ``(D,)`` the columns.
        units: ``(D,)`` their units (``""``: unknown or none).
        angles: ``(D,)`` which are angles (radians; their errors wrap around).
    """

    names: tuple[str, ...]
    units: tuple[str, ...]
    angles: tuple[bool, ...]

    def __post_init__(self) -> None:
        if not len(self.names) == len(self.units) == len(self.angles):
            raise ValueError(f"{len(self.names)} names, {len(self.units)} units and "
                             f"{len(self.angles)} angle flags: one each per target value")


def _is_default(value: object, default: object) -> bool:
    """Whether ``value`` is the flat form's ``default`` (a bool is not a number here)."""
    if default is None or value is None:
        return value is default
    if isinstance(value, bool) != isinstance(default, bool):
        return False
    return bool(value == default)


class TaskKind(type):
    """The metaclass of the task kinds: ``TaskConfig(kind=NAME, **options)`` builds the
    registered class ``NAME`` (a kind called with another ``kind`` too), the flat form's
    options the kind lacks accepted at their defaults, refused otherwise."""

    def __call__(cls, *args: object, **options: object) -> TaskConfig:
        """The kind ``options["kind"]`` (default: ``cls``'s) made with ``options``
        (positional arguments in the flat form's order)."""
        names = [f.name for f in dataclasses.fields(cls)]
        if len(args) > len(names):
            raise TypeError(f"{cls.__name__}() takes at most {len(names)} positional "
                            f"arguments ({len(args)} given)")
        for name, value in zip(names, args, strict=False):
            if name in options:
                raise TypeError(f"{cls.__name__}() got multiple values for {name!r}")
            options[name] = value
        chosen = options.get("kind", cls.kind)
        target = cls if cls is not TaskConfig and chosen == cls.kind else kind(chosen)
        return type.__call__(target, **target.accepted(options))


def _flat(default: object) -> object:
    """A field of the flat form that the kind lacks: held at ``default``."""
    return field(default=default, init=False, repr=False)


@dataclass(frozen=True)
class TaskConfig(metaclass=TaskKind):
    """What to predict from what: the base of the task kinds (``flowbelief.tasks``).

    ``TaskConfig(kind=..., **options)`` builds the registered kind (``temporal``,
    ``history``, ``filter``, ``trajectory``, or one added with
    ``flowbelief.tasks.register``).

    Args:
        kind: the task kind.
        window: keep only the last ``window`` context points (``None``: the whole history;
            5 reproduces the published transformer's view).
        min_history: the smallest context length (published: 5).
        target: columns to predict (state columns; observation columns to forecast them);
            empty: the dataset's ``default_target()`` (``("x", "y")`` for the vehicle data).

    The other fields are the flat form's (see the module docstring): each kind documents
    the ones it has.
    """

    kind: str = "history"
    window: int | None = None
    known_time: bool = _flat(False)
    min_history: int = 5
    target: tuple[str, ...] = ()
    min_time: float = _flat(0.25)
    horizon: int = _flat(1)
    horizon_seconds: float | None = _flat(None)
    horizon_tolerance: float | None = _flat(None)
    steps: int = _flat(12)
    step_seconds: float | None = _flat(None)

    # what the context is: (observations..., t) of kept points (True), or the target's time
    sequence: ClassVar[bool] = True
    # the target is the state at the context's last observation (its time is known)
    target_at_last_observation: ClassVar[bool] = False
    # evaluation groups the pairs by their time ahead of the last observation
    scored_by_time_ahead: ClassVar[bool] = False
    # the target time whose pairs share one context: evaluation estimates the KL divergence
    # of the belief there (None: no such time)
    kl_time: ClassVar[float | None] = None
    # the conditioning network a learned model takes unless told otherwise
    default_conditioner: ClassVar[str] = "lstm"
    # why an option of the flat form is not this kind's (added to the refusal)
    HINTS: ClassVar[Mapping[str, str]] = {}

    def __post_init__(self) -> None:
        if self.window is not None and (not isinstance(self.window, int) or self.window < 1):
            raise ValueError(f"window must be a positive integer or None, got {self.window!r}")
        if not isinstance(self.min_history, int) or self.min_history < 1:
            raise ValueError(f"min_history must be a positive integer, got {self.min_history!r}")
        object.__setattr__(self, "target", tuple(self.target))
        if len(set(self.target)) != len(self.target):
            raise ValueError(f"target names a column twice: {list(self.target)}")

    # --- the options ------------------------------------------------------------------------
    @classmethod
    def options(cls) -> tuple[str, ...]:
        """The options this kind uses (the flat form's others hold their defaults: a
        configuration file need not hold them)."""
        return tuple(f.name for f in dataclasses.fields(cls) if f.init and f.name != "kind")

    @classmethod
    def accepted(cls, options: Mapping[str, object]) -> dict[str, object]:
        """``options`` for this kind's constructor: the flat form's options it lacks
        dropped where they hold their defaults.

        Raises:
            ValueError: such an option set to another value (named, with the kind).
            TypeError: an option no kind of the flat form has.
        """
        fields = dataclasses.fields(cls)
        own = {f.name for f in fields if f.init}
        flat = {f.name: f.default for f in fields if not f.init}
        kept = {}
        for name, value in options.items():
            if name in own:
                kept[name] = value
            elif name not in flat:
                raise TypeError(f"the {cls.kind} task has no option {name!r}; its options: "
                                f"{sorted(own - {'kind'})}")
            elif not _is_default(value, flat[name]):
                raise ValueError(cls.lacking(name))
        return kept

    @classmethod
    def lacking(cls, option: str) -> str:
        """The message refusing ``option``, which this kind lacks."""
        owners = [n for n, k in KINDS.items() if option in k.options()]
        where = " and ".join(owners) + (" tasks" if len(owners) > 1 else " task")
        hint = cls.HINTS.get(option)
        return (f"{option} applies to the {where} only (not the {cls.kind} task"
                + (f": {hint}" if hint else "") + ")")

    # --- the target ---------------------------------------------------------------------------
    @property
    def min_points(self) -> int:
        """The fewest points a trajectory needs to give a pair."""
        return self.min_history

    @property
    def target_columns(self) -> tuple[str, ...]:
        """The column of each of the target's ``D`` values."""
        return self.target

    @property
    def target_dim(self) -> int:
        """The length of the target vector."""
        return len(self.target_columns)

    @property
    def event_shape(self) -> tuple[int, ...]:
        """The target's event shape, ``(D,)`` (``(H, D)`` for a joint target of ``H``
        points), of the resolved task."""
        return (len(self.target),)

    @property
    def tolerance(self) -> float:
        """The accepted time difference of a target given in seconds (0: none)."""
        return 0.0

    @property
    def seconds_ahead(self) -> float | None:
        """The fixed time from the last observation to the target (None: not fixed)."""
        return None

    @property
    def joint_steps(self) -> int | None:
        """``H``, the points of a joint target (None: the target is one point)."""
        return None

    @property
    def time_unknown(self) -> bool:
        """Whether the target's time is unknown to the estimator (no query, no fixed time
        ahead): the belief mixes over when the target point comes."""
        return False

    def describe(self, layout: str | None = None, angles: Sequence[str] = ()
                 ) -> TargetDescription:
        """Names, units and angles of the target's columns (``layout``: the dataset's
        ``metadata["layout"]``; ``"imported"`` data's units are unknown). A column is an
        angle exactly when ``angles`` (the dataset's ``TrajectoryDataset.angles``) names
        it: the unit alone does not make it circular (the vehicle data's heading has none
        such)."""
        units = self.column_units(self.target, layout)
        return TargetDescription(self.target, units, tuple(n in angles for n in self.target))

    def circular_dims(self, angles: Sequence[str]) -> tuple[int, ...]:
        """The target's circular dimensions: the indices of ``target_columns`` (every step's,
        for a joint target) that ``angles`` names (``TrajectoryDataset.angles``)."""
        return circular_dims(self.target_columns, angles)

    @staticmethod
    def column_units(names: tuple[str, ...] | list[str], layout: str | None = None
                     ) -> tuple[str, ...]:
        """The unit of each named column: the simulator's (``SIMULATED_UNITS``); ``""``
        where unknown, and for every column of imported data (``layout == "imported"``),
        whose units are the user's."""
        return tuple("" if layout == "imported" else SIMULATED_UNITS.get(n, "")
                     for n in names)

    def predicted(self, at: float | None = None) -> str:
        """One line saying what the belief is over (``at``: the requested time)."""
        return f"the {self.kind} task's target"

    def resolved(self, dataset: TrajectoryDataset) -> TaskConfig:
        """This task with its target named for ``dataset`` (the default filled in, checked).

        Raises:
            DatasetError: the target names a column the dataset lacks, or one the kind
                refuses (``check_target``).
        """
        target = self.target or dataset.default_target()
        dataset.columns(*target)  # raises naming the missing columns
        self.check_target(dataset, tuple(target))
        return dataclasses.replace(self, target=tuple(target))

    def check_target(self, dataset: TrajectoryDataset, target: tuple[str, ...]) -> None:
        """Refuse a ``target`` this kind cannot predict on ``dataset`` (``DatasetError``)."""

    # --- the pairs ----------------------------------------------------------------------------
    def pairs(self, dataset: TrajectoryDataset) -> Pairs:
        """The (context, target) pairs of the resolved task on ``dataset``, as rows."""
        raise NotImplementedError(f"the {self.kind} task does not build pairs")

    def context(self, dataset: TrajectoryDataset) -> tuple[np.ndarray, tuple[str, ...]]:
        """``(N, F)`` the context features of every point, and their names: the
        observations and the time."""
        features = np.concatenate([dataset.observations, dataset.times[:, None]], axis=1)
        return features, tuple(dataset.observation_names) + ("t",)

    def query(self, dataset: TrajectoryDataset, targets: np.ndarray) -> np.ndarray | None:
        """``(P, Q)`` what each pair's context is queried with, given its target rows: the
        target's time with ``known_time``; None: no query."""
        return dataset.times[targets, None] if self.known_time else None

    def no_pairs_hint(self) -> str:
        """What a trajectory needs beyond ``min_points`` to give a pair (the error's end)."""
        return ""

    def step_spacing(self, dataset: TrajectoryDataset) -> float | None:
        """The spacing of a joint target's times (None: no joint target, or no step)."""
        return None

    def kl_context(self) -> np.ndarray:
        """``(T, F)`` the context of the pairs at ``kl_time``."""
        raise ValueError(f"the {self.kind} task has no KL time")

    # --- plain data ---------------------------------------------------------------------------
    def to_dict(self) -> dict:
        """Plain data (TOML- and JSON-ready) that ``from_dict`` reads back: the flat form."""
        values = dataclasses.asdict(self)
        values["target"] = list(self.target)
        return values

    @classmethod
    def from_dict(cls, values: dict, section: str = "task options") -> TaskConfig:
        """The inverse of ``to_dict`` (checked; the flat form of any version).

        Raises:
            ConfigError: unknown keys, wrong types or values, naming the key.
        """
        chosen = values.get("kind", cls.kind) if isinstance(values, dict) else None
        target = KINDS.get(chosen, cls) if isinstance(chosen, str) else cls
        return from_dict(target, values, section)


def check_positive(name: str, value: float) -> None:
    """Refuse a time in seconds that is not positive and finite."""
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be positive and finite, got {value!r}")


def check_count(name: str, value: object, what: str) -> None:
    """Refuse a count that is not a positive integer (a bool is not one)."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive number of {what}, got {value!r}")


def spacing_tolerance(spacing: float | None, tolerance: float | None) -> float:
    """The accepted time difference of targets ``spacing`` apart (0 without a spacing;
    ``tolerance`` None: 0.1 % of it, i.e. regular sampling)."""
    if spacing is None:
        return 0.0
    return 1e-3 * spacing if tolerance is None else tolerance


def check_tolerance(spacing: float | None, tolerance: float | None) -> None:
    """Refuse a ``horizon_tolerance`` without a spacing, or outside ``[0, spacing)``."""
    if tolerance is None:
        return
    if spacing is None:
        raise ValueError("horizon_tolerance applies with horizon_seconds (history) or "
                         "step_seconds (trajectory) only")
    if not (math.isfinite(tolerance) and 0 <= tolerance < spacing):
        raise ValueError(f"horizon_tolerance must lie in [0, {spacing}), got {tolerance!r}")
