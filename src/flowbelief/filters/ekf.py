"""The extended Kalman filter kind (``--model ekf``): a system's EKF (``system_kalman``),
its Jacobians by ``torch.func``. The paper's vehicle has no EKF here (its UKF and its
particle filter are the baselines of its published comparison)."""

from __future__ import annotations

__all__ = ["EKFOptions", "build_ekf", "load_ekf"]

from dataclasses import dataclass

from flowbelief.data.tasks import Standardizer, TaskData
from flowbelief.data.trajectories import TrajectoryDataset
from flowbelief.filters.classical import ClassicalEstimator, load_classical
from flowbelief.filters.system_kalman import SystemKalmanFilter
from flowbelief.filters.system_model import is_system_record, system_options
from flowbelief.registry import Spec
from flowbelief.schema import ConfigError
from flowbelief.validation import check_number


@dataclass(frozen=True)
class EKFOptions:
    """The EKF's options (``[model.options]``).

    Args:
        jitter: added to every predicted covariance's diagonal (numerical stability).
    """

    jitter: float = 1e-10

    def __post_init__(self) -> None:
        check_number("jitter", self.jitter, low=0.0, low_open=True)


def build_ekf(spec: Spec, data: TaskData, standardizer: Standardizer,
              vehicle: dict | None = None, dataset: TrajectoryDataset | None = None
              ) -> ClassicalEstimator:
    """The EKF of the dataset's system (the registry's builder).

    Raises:
        ConfigError: data not simulated from a system (the vehicle, imported data).
    """
    if not is_system_record(vehicle):
        raise ConfigError("model.kind = 'ekf' needs data simulated from a system "
                          "(flowbelief simulate --system ...); for the vehicle use ukf or pf")
    values = system_options("ekf", EKFOptions, spec.options, ("jitter",))
    return ClassicalEstimator("ekf", SystemKalmanFilter(vehicle, data.config, "ekf", **values),
                              standardizer)


def load_ekf(checkpoint: dict, standardizer: Standardizer | None = None) -> ClassicalEstimator:
    """The EKF saved as ``checkpoint`` (the registry's loader)."""
    return load_classical("ekf", SystemKalmanFilter.from_config, checkpoint, standardizer)
