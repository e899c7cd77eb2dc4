"""flowbelief: beliefs over a vehicle's state with conditional normalizing flows."""

__all__ = [
    "Belief",
    "Estimator",
    "ImportConfig",
    "RunConfig",
    "TaskConfig",
    "TrajectoryDataset",
    "VehicleConfig",
    "__version__",
    "build_task",
    "evaluate",
    "load",
    "load_dataset",
    "read_trajectories",
    "save_dataset",
    "simulate",
    "train",
]

__version__ = "0.1.0"

from flowbelief import _compat
from flowbelief.belief import Belief
from flowbelief.config import RunConfig
from flowbelief.data.hdf5 import load as load_dataset
from flowbelief.data.hdf5 import save as save_dataset
from flowbelief.data.importers import ImportConfig, read_trajectories
from flowbelief.data.tasks import TaskConfig, build_task
from flowbelief.data.trajectories import TrajectoryDataset
from flowbelief.runs.estimator import Estimator, load
from flowbelief.runs.pipeline import evaluate_run as evaluate
from flowbelief.runs.pipeline import train_run as train
from flowbelief.vehicle.simulator import VehicleConfig, simulate

_compat.install()  # the module paths of 0.1 (flowbelief.model, ...), deprecated
