"""The shuffle-buffer minibatch stream both trainers use."""

from __future__ import annotations

import numpy as np
import pytest

from training.batches import shuffle_buffer_batches


def test_batches_cover_the_epochs_and_are_shuffled() -> None:
    batches = shuffle_buffer_batches(lambda: range(100), 8, 4, np.random.default_rng(0), "empty")
    items = [x for _ in range(46) for x in next(batches)]  # 184 items: one epoch through the buffer
    assert all(0 <= x < 100 for x in items)
    assert set(items[:92]) <= set(range(100)) and len(set(items[:92])) == 92  # no repeats within an epoch
    assert items[:92] != sorted(items[:92])


def test_a_small_epoch_is_sampled_from_the_buffer_and_an_empty_one_fails() -> None:
    small = shuffle_buffer_batches(lambda: range(3), 8, 5, np.random.default_rng(0), "empty")
    assert all(len(b) == 5 and set(b) <= {0, 1, 2} for b in (next(small) for _ in range(4)))
    with pytest.raises(ValueError, match="nothing here"):
        next(shuffle_buffer_batches(lambda: [], 8, 5, np.random.default_rng(0), "nothing here"))
