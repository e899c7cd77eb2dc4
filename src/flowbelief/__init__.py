"""flowbelief: beliefs over a vehicle's state with conditional normalizing flows."""

__version__ = "0.1.0"

from flowbelief.belief import Belief
from flowbelief.config import RunConfig
from flowbelief.datasets import TrajectoryDataset
from flowbelief.datasets import load as load_dataset
from flowbelief.datasets import save as save_dataset
from flowbelief.dynamics import VehicleConfig, simulate
from flowbelief.estimators import Estimator, load
from flowbelief.importers import ImportConfig, read_trajectories
from flowbelief.pipeline import evaluate_run as evaluate
from flowbelief.pipeline import train_run as train
from flowbelief.tasks import TaskConfig, build_task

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
