"""The classical estimators: Bayesian filters with a known or fitted state-space model.

``ukf`` (unscented Kalman filter with the true vehicle model), ``particle`` (the
Bayes-optimal reference), ``cv_kalman`` (a constant-velocity Kalman filter fitted on the
data), ``classical`` (any of them behind the estimator contract).
"""
