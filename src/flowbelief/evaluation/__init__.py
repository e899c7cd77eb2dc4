"""Scores and figures: log-likelihood, HPD coverage, calibration, the temporal task's KL.

``scoring`` (an estimator on held-out task data), ``metrics`` (the estimators of the
scores), ``forecasting`` (sample-based forecasting metrics), ``plots``.
"""

__all__ = ["KL_TIME", "coverage_ranks", "score", "target_log_prob"]

from flowbelief.evaluation.scoring import KL_TIME, coverage_ranks, score, target_log_prob

