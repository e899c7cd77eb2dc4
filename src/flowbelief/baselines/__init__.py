"""Classical model-based baselines: the unscented Kalman filter and the particle filter.

Both follow the shared baseline contract: ``Baseline(vehicle, task, **options)``,
``predict(batch) -> torch.distributions.Distribution`` with batch shape ``[B]`` and event
shape ``[2]`` (the target position in metres, float64), ``config()`` (plain JSON-able data)
and ``from_config(data)``.

- ``UKFBaseline``: model-aware UKF with the branch ``psi`` as a Gaussian state.
- ``ParticleFilterBaseline``: the Bayes-optimal reference (particle filter with the true
  model, the branch marginalized exactly, Rao-Blackwellized by linearization).
"""

from flowbelief.baselines.particle import ParticleFilterBaseline, convergence
from flowbelief.baselines.ukf import UKFBaseline

__all__ = ["ParticleFilterBaseline", "UKFBaseline", "convergence"]
