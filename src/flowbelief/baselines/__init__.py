"""Baselines behind the same estimator contract as the flows.

Learned: ``mdn`` (mixture density network), ``cvae`` (conditional VAE, log-likelihood a
bound). Importing this package registers them with ``flowbelief.estimators``.
"""

from flowbelief.baselines.cvae import ConditionalVAE
from flowbelief.baselines.mdn import MixtureDensityNetwork
from flowbelief.estimators import learned, register

__all__ = ["ConditionalVAE", "MixtureDensityNetwork"]

register("mdn", learned(MixtureDensityNetwork), MixtureDensityNetwork.from_checkpoint)
register("cvae", learned(ConditionalVAE), ConditionalVAE.from_checkpoint)
