"""Baselines behind the same estimator contract as the flows.

Learned: ``mdn`` (mixture density network), ``cvae`` (conditional VAE, log-likelihood a
bound). Classical, with the true vehicle model and no training: ``ukf`` (model-aware UKF
with the branch ``psi`` as a Gaussian state) and ``pf`` (the Bayes-optimal reference: a
particle filter with the true model, the branch marginalized exactly, Rao-Blackwellized by
linearization). Model-free, fitted on the training data: ``cv-kalman`` (a constant-velocity
Kalman filter per observation dimension, noise levels by maximum likelihood), for imported
data. Importing this package registers them with ``flowbelief.estimators``.
"""

from flowbelief.filters.classical import ClassicalEstimator, classical, fitted
from flowbelief.filters.cv_kalman import CVKalmanBaseline
from flowbelief.filters.particle import ParticleFilterBaseline, convergence
from flowbelief.filters.ukf import UKFBaseline
from flowbelief.models.cvae import ConditionalVAE
from flowbelief.models.mdn import MixtureDensityNetwork
from flowbelief.runs.estimator import learned, register

__all__ = [
    "CVKalmanBaseline",
    "ClassicalEstimator",
    "ConditionalVAE",
    "MixtureDensityNetwork",
    "ParticleFilterBaseline",
    "UKFBaseline",
    "convergence",
]

register("mdn", learned(MixtureDensityNetwork), MixtureDensityNetwork.from_checkpoint)
register("cvae", learned(ConditionalVAE), ConditionalVAE.from_checkpoint)
register("ukf", *classical("ukf", UKFBaseline))
register("pf", *classical("pf", ParticleFilterBaseline))
register("cv-kalman", *fitted("cv-kalman", CVKalmanBaseline))
