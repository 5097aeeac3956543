"""Perception embeddings of a data set's frames, kept on disk between goal-flow trainings.

Embedding the frames with the frozen perception encoder is most of a goal-flow training run on
a CPU (about 12 frames/s on the fp32 path of a 2-core AVX2 machine: 35 of the 44 minutes of the
tenth round's run). The embedding of frame ``t`` of an episode depends only on that frame (image,
route, speeds), the perception weights and the precision path, so it is computed once:

    <data>/embeddings/<perception model version>-<precision>/<episode>.npz

holds ``t`` (frame indices) and ``m`` (float32 embeddings, one row each), and the size and
modification time of the episode archive it was computed from; an archive that changed since
(re-collected under the same name) invalidates its file. Writes are atomic. Only a frozen encoder
with a version is cached (``model_version`` and ``precision`` attributes, as
:class:`services.perception.inference.PerceptionRuntime` has); fine-tuning's encoder changes
every step and is never cached.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from services.runtime.checkpoints import atomic_replace

__all__ = ["EmbeddingCache"]


class EmbeddingCache:
    """Embeddings of ``root``'s frames by ``(episode, t)`` for one encoder (module docstring)."""

    def __init__(self, root: Path | str, model_version: str, precision: str) -> None:
        self.root = Path(root)
        self.folder = self.root / "embeddings" / f"{model_version}-{precision}"
        self._loaded: dict[str, dict[int, np.ndarray]] = {}
        self._new: dict[str, dict[int, np.ndarray]] = {}
        self.hits = 0
        self.misses = 0

    @classmethod
    def for_encoder(cls, root: Path | str, encoder: Any) -> EmbeddingCache | None:
        """A cache for ``encoder``, or None when it has no version to key by."""
        version, precision = getattr(encoder, "model_version", None), getattr(encoder, "precision", None)
        if not isinstance(version, str) or not isinstance(precision, str):
            return None
        return cls(root, version, precision)

    def _stamp(self, episode: str) -> np.ndarray:
        stat = (self.root / "episodes" / f"{episode}.npz").stat()
        return np.array([stat.st_size, stat.st_mtime_ns], dtype=np.int64)

    def _episode(self, episode: str) -> dict[int, np.ndarray]:
        if episode not in self._loaded:
            table: dict[int, np.ndarray] = {}
            path = self.folder / f"{episode}.npz"
            if path.exists():
                with np.load(path) as archive:
                    if np.array_equal(archive["stamp"], self._stamp(episode)):
                        table = {int(t): m for t, m in zip(archive["t"], archive["m"], strict=True)}
            self._loaded[episode] = table
        return self._loaded[episode]

    def get(self, episode: str, t: int) -> np.ndarray | None:
        """The stored embedding of frame ``t`` of ``episode``, or None."""
        found = self._episode(episode).get(int(t))
        if found is None:
            self.misses += 1
        else:
            self.hits += 1
        return found

    def put(self, episode: str, t: int, embedding: np.ndarray) -> None:
        """Remember a computed embedding (written by :meth:`save`)."""
        value = np.asarray(embedding, dtype=np.float32)
        self._episode(episode)[int(t)] = value
        self._new.setdefault(episode, {})[int(t)] = value

    @property
    def unsaved(self) -> int:
        """Embeddings computed since the last :meth:`save`."""
        return sum(len(table) for table in self._new.values())

    def save(self) -> None:
        """Write every episode that got new embeddings (atomically, with the archive's stamp)."""
        self.folder.mkdir(parents=True, exist_ok=True)
        for episode in sorted(self._new):
            table = self._episode(episode)
            ts = np.array(sorted(table), dtype=np.int64)
            ms = np.stack([table[int(t)] for t in ts]).astype(np.float32)
            stamp = self._stamp(episode)

            def write(tmp: Path, ts: np.ndarray = ts, ms: np.ndarray = ms, stamp: np.ndarray = stamp) -> None:
                with tmp.open("wb") as fh:
                    np.savez(fh, t=ts, m=ms, stamp=stamp)

            atomic_replace(self.folder / f"{episode}.npz", write)
        self._new.clear()
