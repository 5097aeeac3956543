"""Endless shuffled minibatches from a streamed epoch: the scheme both trainers use.

Each epoch is a fresh iterable (a callable makes it). Items pass through a shuffle buffer of
``buffer_size``: an item arriving at a full buffer swaps with a random resident, which joins the
pending batch. If a whole epoch fits in the buffer, batches are drawn from it at random
instead, with replacement when it holds fewer items than a batch.

>>> import numpy as np
>>> batches = shuffle_buffer_batches(lambda: range(10), 4, 3, np.random.default_rng(0), "empty")
>>> sorted(len(next(batches)) for _ in range(5))
[3, 3, 3, 3, 3]
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from typing import TypeVar

import numpy as np

__all__ = ["shuffle_buffer_batches"]

T = TypeVar("T")


def shuffle_buffer_batches(
    epoch: Callable[[], Iterable[T]],
    buffer_size: int,
    batch_size: int,
    rng: np.random.Generator,
    empty_message: str,
) -> Iterator[list[T]]:
    """Endless lists of ``batch_size`` items (see the module docstring); ``ValueError(empty_message)``
    if an epoch yields nothing."""
    buffer: list[T] = []
    pending: list[T] = []
    while True:
        seen = 0
        for item in epoch():
            seen += 1
            if len(buffer) < buffer_size:
                buffer.append(item)
                continue
            i = int(rng.integers(len(buffer)))
            buffer[i], item = item, buffer[i]
            pending.append(item)
            if len(pending) == batch_size:
                yield pending
                pending = []
        if seen == 0:
            raise ValueError(empty_message)
        if len(buffer) < buffer_size:
            while True:
                idx = rng.choice(len(buffer), size=batch_size, replace=len(buffer) < batch_size)
                yield [buffer[int(i)] for i in idx]
