"""The task kinds by name: a plain table.

A new task is one module (a frozen dataclass subclass of ``TaskConfig`` with its options and
hooks) and one line here, or one ``register(cls)`` call from outside the package.

Example:
    >>> from flowbelief.tasks import registry
    >>> registry.names()
    ('temporal', 'history', 'filter', 'trajectory')
    >>> registry.kind("filter").__name__
    'FilterTask'
"""

from __future__ import annotations

__all__ = ["kind", "names", "register"]

from flowbelief.tasks.base import KINDS, TaskConfig, kind
from flowbelief.tasks.filter import FilterTask
from flowbelief.tasks.history import HistoryTask
from flowbelief.tasks.temporal import TemporalTask
from flowbelief.tasks.trajectory import TrajectoryTask

KINDS.update({
    "temporal": TemporalTask,
    "history": HistoryTask,
    "filter": FilterTask,
    "trajectory": TrajectoryTask,
})


def names() -> tuple[str, ...]:
    """Every task kind's name, built-in ones first."""
    return tuple(KINDS)


def register(cls: type[TaskConfig]) -> type[TaskConfig]:
    """Add (or replace) the task kind ``cls`` under its ``kind`` (usable as a decorator).

    Raises:
        TypeError: ``cls`` is not a frozen dataclass subclass of ``TaskConfig`` whose
            ``kind`` field defaults to its name.
    """
    own = isinstance(cls, type) and issubclass(cls, TaskConfig) and cls is not TaskConfig \
        and "__dataclass_fields__" in cls.__dict__  # decorated itself, not only inheriting
    if not (own and cls.__dataclass_params__.frozen and "kind" in cls.__dict__):
        raise TypeError(f"a task kind is a frozen dataclass subclass of TaskConfig that "
                        f"declares its kind (kind: str = 'name'), got {cls!r}")
    if not isinstance(cls.kind, str) or not cls.kind:
        raise TypeError(f"{cls.__name__}.kind must be a non-empty name, got {cls.kind!r}")
    KINDS[cls.kind] = cls
    return cls
