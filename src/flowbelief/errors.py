"""Exceptions shared across layers (the others live beside what raises them:
``validation.InputError``, ``data.trajectories.DatasetError``, ``schema.ConfigError``,
``runs.estimator.RunError``)."""

__all__ = ["TrainingError"]


class TrainingError(RuntimeError):
    """Training cannot go on (e.g. the loss became NaN); the last good checkpoint is kept."""
