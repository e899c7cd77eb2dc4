"""Task kinds: what to predict from what, one class per kind in a registry.

``TaskConfig(kind="history", window=5)`` builds the registered kind (``temporal``,
``history``, ``filter``, ``trajectory``; ``flowbelief.tasks.register`` adds one). Each kind
holds its own options and the hooks (pairs, target, timing, scoring) the rest of flowbelief
calls; ``flowbelief.data.tasks.build_task`` turns its pairs into tensors.
"""

from __future__ import annotations

__all__ = ["KINDS", "TargetDescription", "TaskConfig", "UnknownTask", "kind", "names",
           "register"]

from flowbelief.tasks.base import KINDS, TargetDescription, TaskConfig, UnknownTask
from flowbelief.tasks.registry import kind, names, register
