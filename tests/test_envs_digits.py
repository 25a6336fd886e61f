"""fleetmerge.envs.digits: row sequences, a stratified split fixed by the seed, and accuracy."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from sklearn.datasets import load_digits

from fleetmerge.envs.digits import NUM_CLASSES, DigitsData, accuracy, load_digits_sequences


@pytest.fixture(scope="module")
def data() -> DigitsData:
    return load_digits_sequences()


def nearest_centroid(train: DigitsData) -> np.ndarray:
    """(10, 64) mean training image of each class."""
    flat = train.x_train.reshape(len(train.x_train), -1)
    return np.stack([flat[train.y_train == k].mean(axis=0) for k in range(NUM_CLASSES)])


def test_split_shapes_dtypes_and_range(data: DigitsData) -> None:
    # Assert
    assert data.x_train.shape == (1347, 8, 8) and data.x_test.shape == (450, 8, 8)
    assert data.x_train.dtype == np.float32 and data.y_train.dtype == np.int64
    assert data.x_train.min() == 0.0 and data.x_train.max() == 1.0
    assert set(np.unique(data.y_test)) == set(range(NUM_CLASSES))


def test_sequences_are_the_image_rows_scaled_to_unit_range(data: DigitsData) -> None:
    # Prepare: all 1797 images are distinct, so each sequence identifies its image
    images = load_digits().images / 16.0
    index = {image.astype(np.float32).tobytes(): k for k, image in enumerate(images)}
    labels = load_digits().target
    # Execute
    found = [index[x.tobytes()] for x in np.concatenate([data.x_train, data.x_test])]
    # Assert: step t is row t (not column t) and train + test is an exact cover of the data set
    assert sorted(found) == list(range(1797))
    assert np.array_equal(data.x_train[0][2], images[found[0]][2].astype(np.float32))
    assert np.array_equal(np.concatenate([data.y_train, data.y_test]), labels[found])


def test_split_is_stratified_and_fixed_by_the_seed(data: DigitsData) -> None:
    # Execute
    again = load_digits_sequences(seed=0)
    other = load_digits_sequences(seed=1)
    small = load_digits_sequences(test_fraction=0.1, seed=0)
    # Assert
    assert np.array_equal(data.x_test, again.x_test) and np.array_equal(data.y_train, again.y_train)
    assert not np.array_equal(data.y_test, other.y_test)
    full = np.bincount(np.concatenate([data.y_train, data.y_test]))
    assert np.all(np.abs(np.bincount(data.y_test) - 0.25 * full) <= 1.0)
    assert len(small.y_test) == 180


def test_a_nearest_centroid_classifier_learns_the_split(data: DigitsData) -> None:
    # Prepare
    centroids = nearest_centroid(data)
    flat = data.x_test.reshape(len(data.x_test), -1)
    # Execute
    logits = -((flat[:, None, :] - centroids[None]) ** 2).sum(axis=-1)
    # Assert
    assert accuracy(logits, None, data.y_test) > 0.85  # measured 0.907 (labels match the images)


def test_accuracy_accepts_labels_logits_callables_and_tensors() -> None:
    # Prepare: 3 of 4 correct
    y = np.array([0, 1, 2, 3])
    predictions = np.array([0, 1, 2, 0])
    logits = np.eye(NUM_CLASSES)[predictions]
    x = np.zeros((4, 8, 8), dtype=np.float32)
    # Execute / Assert
    assert accuracy(predictions, None, y) == 0.75
    assert accuracy(logits, None, y) == 0.75
    assert accuracy(lambda inputs: logits[: len(inputs)], x, y) == 0.75
    assert accuracy(torch.tensor(logits, requires_grad=True), None, torch.tensor(y)) == 0.75


def test_accuracy_and_loading_errors_are_clear() -> None:
    # Prepare
    y = np.array([0, 1, 2])
    # Execute / Assert
    with pytest.raises(ValueError, match="must match labels"):
        accuracy(np.zeros(4, dtype=np.int64), None, y)
    with pytest.raises(ValueError, match="must match labels"):
        accuracy(np.zeros((2, 10)), None, y)
    with pytest.raises(ValueError, match="x is required"):
        accuracy(lambda inputs: inputs, None, y)
    with pytest.raises(ValueError, match="test_fraction"):
        load_digits_sequences(test_fraction=1.0)
    with pytest.raises(ValueError, match=r"x must be float32 \(N, 8, 8\)"):
        DigitsData(
            x_train=np.zeros((2, 8, 7), dtype=np.float32),
            y_train=np.zeros(2, dtype=np.int64),
            x_test=np.zeros((1, 8, 8), dtype=np.float32),
            y_test=np.zeros(1, dtype=np.int64),
        )
