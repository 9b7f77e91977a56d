"""Exceptions for errors a user can cause (bad files, bad options, bad data).

Everything the command line reports with exit status 2 derives from `StereoError`; anything else is a bug
and may raise freely. Messages name the dataset, file or key at fault.
"""
from __future__ import annotations


class StereoError(Exception):
    """Base of all user-caused errors in `stereo` (and `orchestrator`)."""


class FormatError(StereoError):
    """A file cannot be decoded: missing, truncated, bad header, wrong size or type."""

    def __init__(self, path, message: str):
        self.path = str(path)
        self.detail = message
        super().__init__(f"{path}: {message}")


class DatasetError(StereoError):
    """A dataset is missing, empty, incomplete or inconsistent."""

    def __init__(self, dataset: str, message: str):
        self.dataset = dataset
        super().__init__(f"dataset {dataset!r}: {message}")


class ModelError(StereoError):
    """Unknown model, bad model arguments, or a checkpoint that does not match the model."""


class TrainingError(StereoError):
    """Training cannot go on (non-finite loss, unusable configuration)."""


class EvaluationError(StereoError):
    """Evaluation cannot go on (missing or mis-sized prediction, unknown protocol, out of memory)."""
