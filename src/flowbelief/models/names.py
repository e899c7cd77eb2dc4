"""The names of the learned models' parts, in a module that imports nothing (no torch), so
that the command line lists them as choices and its ``--help`` stays fast.

``CONDITIONERS``: the conditioning networks (``flowbelief.models.conditioners``);
``FAMILIES``: the flow transform families (``flowbelief.models.flows``).
"""

from __future__ import annotations

__all__ = ["CONDITIONERS", "FAMILIES"]

CONDITIONERS = ("identity", "mlp", "rnn", "gru", "lstm", "transformer", "transformer-encdec")
FAMILIES = ("maf", "nsf", "unaf")
