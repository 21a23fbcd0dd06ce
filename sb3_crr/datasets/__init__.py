"""Datasets: the one in-memory form (``OfflineDataset``) and the readers and writers around it."""

from sb3_crr.datasets.dataset import DatasetError, OfflineDataset

__all__ = ["DatasetError", "OfflineDataset"]
