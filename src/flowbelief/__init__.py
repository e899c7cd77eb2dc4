"""flowbelief: beliefs over a vehicle's or any system's state with conditional normalizing
flows."""

__all__ = [
    "Belief",
    "TrainedEstimator",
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
    "simulate_system",
    "train",
]

__version__ = "0.1.0"

import importlib

# the API, imported on first use (module __getattr__ below), not here: ``import flowbelief``
# and ``flowbelief --help`` must not import torch, which most of these modules do
_API = {
    "Belief": ("flowbelief.belief", "Belief"),
    "TrainedEstimator": ("flowbelief.runs.estimator", "TrainedEstimator"),
    "ImportConfig": ("flowbelief.data.importers", "ImportConfig"),
    "RunConfig": ("flowbelief.config", "RunConfig"),
    "TaskConfig": ("flowbelief.data.tasks", "TaskConfig"),
    "TrajectoryDataset": ("flowbelief.data.trajectories", "TrajectoryDataset"),
    "VehicleConfig": ("flowbelief.vehicle.model", "VehicleConfig"),
    "build_task": ("flowbelief.data.tasks", "build_task"),
    "evaluate": ("flowbelief.runs.pipeline", "evaluate_run"),
    "load": ("flowbelief.runs.estimator", "load"),
    "load_dataset": ("flowbelief.data.hdf5", "load"),
    "read_trajectories": ("flowbelief.data.importers", "read_trajectories"),
    "save_dataset": ("flowbelief.data.hdf5", "save"),
    "simulate": ("flowbelief.vehicle.simulator", "simulate"),
    "simulate_system": ("flowbelief.systems.simulate", "simulate_system"),
    "train": ("flowbelief.runs.pipeline", "train_run"),
}


def __getattr__(name: str) -> object:
    """``flowbelief.NAME`` for the API above, imported when first asked for."""
    if name in _API:
        module, attribute = _API[name]
        value = getattr(importlib.import_module(module), attribute)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'flowbelief' has no attribute {name!r}")


def __dir__() -> list[str]:
    """The module's names, the lazily imported API included."""
    return sorted({*globals(), *_API})

