"""Runs: training into a run directory, and loading, evaluating and serving it.

``pipeline`` (data, task, model, training, scores), ``training`` (``fit``), ``distributed``
(``torchrun`` data-parallel helpers), ``estimator`` (a loaded run: ``flowbelief.load``).
"""
