"""Deprecated: the baselines now live in ``flowbelief.models`` (``mdn``, ``cvae``) and
``flowbelief.filters`` (``ukf``, ``particle``, ``cv_kalman``, ``classical``), and every
estimator kind is listed in ``flowbelief.registry``. This package re-exports them for one
release."""

__all__ = [
    "CVKalmanBaseline",
    "ClassicalEstimator",
    "ConditionalVAE",
    "MixtureDensityNetwork",
    "ParticleFilterBaseline",
    "UKFBaseline",
    "convergence",
]

import warnings

from flowbelief.filters.classical import ClassicalModel as ClassicalEstimator
from flowbelief.filters.cv_kalman import CVKalmanBaseline
from flowbelief.filters.particle import ParticleFilterBaseline, convergence
from flowbelief.filters.ukf import UKFBaseline
from flowbelief.models.cvae import ConditionalVAE
from flowbelief.models.mdn import MixtureDensityNetwork

warnings.warn("flowbelief.baselines is deprecated and will be removed in flowbelief 0.3; "
              "import from flowbelief.models and flowbelief.filters", DeprecationWarning,
              stacklevel=2)
