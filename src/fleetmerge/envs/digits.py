"""Supervised benchmark: sklearn's 8x8 digits read as sequences of 8 pixel rows.

Each image is an 8-step sequence: at step t the model sees row t (8 pixels, top row first) and
after the last step it predicts one of 10 classes; the score is accuracy. The data ship with
scikit-learn (1797 images, no download). Splitting the training set among robots is
``fleetmerge.data.partition``'s job, not this module's.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["NUM_CLASSES", "DigitsData", "accuracy", "load_digits_sequences"]

NUM_CLASSES = 10
SEQUENCE_LENGTH = 8  # steps (pixel rows)
ROW_DIM = 8  # features per step (pixels per row)
_MAX_INTENSITY = 16.0  # load_digits pixel values are integers 0..16


def _check_split(name: str, x: np.ndarray, y: np.ndarray) -> None:
    shape = (SEQUENCE_LENGTH, ROW_DIM)
    if x.ndim != 3 or x.shape[1:] != shape or x.dtype != np.float32:
        raise ValueError(f"{name}: x must be float32 (N, 8, 8), got {x.dtype} {x.shape}")
    if y.shape != (x.shape[0],) or y.dtype != np.int64:
        raise ValueError(f"{name}: y must be int64 ({x.shape[0]},), got {y.dtype} {y.shape}")


@dataclass(frozen=True, eq=False)
class DigitsData:
    """A train/test split of the digits sequences."""

    x_train: np.ndarray
    """(N_train, 8, 8) float32 in [0, 1]: sequence of 8 rows (time first) of 8 pixels."""
    y_train: np.ndarray
    """(N_train,) int64 class labels 0..9."""
    x_test: np.ndarray
    """(N_test, 8, 8) float32 in [0, 1]."""
    y_test: np.ndarray
    """(N_test,) int64 class labels 0..9."""

    def __post_init__(self) -> None:
        _check_split("train", self.x_train, self.y_train)
        _check_split("test", self.x_test, self.y_test)


def load_digits_sequences(*, test_fraction: float = 0.25, seed: int = 0) -> DigitsData:
    """Load the digits as row sequences, split stratified by class, the split fixed by ``seed``.

    Pixels are scaled from 0..16 to [0, 1]. With the default ``test_fraction`` the split has
    1347 training and 450 test sequences.
    """
    from sklearn.datasets import load_digits
    from sklearn.model_selection import train_test_split

    if not 0.0 < test_fraction < 1.0:
        raise ValueError(f"test_fraction must lie in (0, 1), got {test_fraction}")
    bunch = load_digits()
    x = (np.asarray(bunch.images, dtype=np.float64) / _MAX_INTENSITY).astype(np.float32)
    y = np.asarray(bunch.target, dtype=np.int64)
    x_train, x_test, y_train, y_test = train_test_split(
        x, y, test_size=test_fraction, random_state=seed, stratify=y
    )
    return DigitsData(x_train=x_train, y_train=y_train, x_test=x_test, y_test=y_test)


def _to_numpy(value: Any) -> np.ndarray:
    """numpy view of an array-like, including a torch tensor (detached, moved to the CPU)."""
    if hasattr(value, "detach"):
        value = value.detach().cpu().numpy()
    return np.asarray(value)


def accuracy(
    logits_or_predict: np.ndarray | Callable[[np.ndarray], Any], x: np.ndarray | None, y: np.ndarray
) -> float:
    """Fraction of correct predictions, in [0, 1].

    Args:
        logits_or_predict: predicted labels (N,), class scores (N, 10) (argmax taken), or a
            callable mapping ``x`` to either (numpy or torch output).
        x: (N, 8, 8) inputs, used only when ``logits_or_predict`` is callable (may be None otherwise).
        y: (N,) true labels.
    """
    labels = _to_numpy(y)
    if callable(logits_or_predict):
        if x is None:
            raise ValueError("accuracy: x is required when a predict function is given")
        logits_or_predict = logits_or_predict(x)
    output = _to_numpy(logits_or_predict)
    predictions = output.argmax(axis=1) if output.ndim == 2 else output
    if predictions.shape != labels.shape or labels.ndim != 1 or labels.size == 0:
        raise ValueError(
            f"accuracy: predictions (N,) or logits (N, C) must match labels (N,) with N > 0; "
            f"got output {output.shape} and labels {labels.shape}"
        )
    return float(np.mean(predictions == labels))
