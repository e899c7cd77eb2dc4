"""Scores and figures: log-likelihood, HPD coverage, calibration, the temporal task's KL.

``scoring`` (an estimator on held-out task data), ``metrics`` (the estimators of the
scores), ``plots``.
"""

from flowbelief.evaluation.scoring import KL_TIME, coverage_ranks, score, target_log_prob

__all__ = ["KL_TIME", "coverage_ranks", "score", "target_log_prob"]
