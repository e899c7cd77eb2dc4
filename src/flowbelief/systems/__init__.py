"""State-space models: the protocol a user's system follows (``base``), its checks
(``checks``), finding one by name or file (``loading``) and simulating it (``simulate``);
the shipped systems (``pendulum``, ``bearing``, ``linear``)."""

from flowbelief.systems.base import (
    GaussianSystem,
    System,
    has_gaussian,
    normal_log_prob,
    wrap_angle,
)
from flowbelief.systems.checks import CheckedSystem, SystemModelError
from flowbelief.systems.loading import from_record, make_system, names, record

__all__ = ["CheckedSystem", "GaussianSystem", "System", "SystemModelError", "from_record",
           "has_gaussian", "make_system", "names", "normal_log_prob", "record", "wrap_angle"]
