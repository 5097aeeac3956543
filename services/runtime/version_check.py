"""One warning per unexpected upstream model version, with a bound on how many are remembered.

A goal flow or cil head is trained on one perception model's embeddings; embeddings from another
version are still answered, with a warning. Versions come from the wire, so a sender could make
up a new one per message: the warner remembers at most ``max_versions`` of them and, once that
many were warned about, says so once and stays quiet (no unbounded set, no log flood).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

__all__ = ["VersionWarner"]


@dataclass
class VersionWarner:
    """Warn once per unexpected ``version`` (see the module docstring).

    Attributes:
        expected: the version the model was trained on ("" or None: nothing is checked).
        consumer: what was trained on it, for the message (e.g. ``"this goal flow"``).
        logger: where the warnings go.
        max_versions: most distinct versions warned about.
    """

    expected: str | None
    consumer: str
    logger: logging.Logger
    max_versions: int = 16
    _warned: set[str] = field(default_factory=set, repr=False)
    _saturated: bool = field(default=False, repr=False)

    def check(self, version: str) -> None:
        """Log a warning the first time an unexpected non-empty ``version`` is seen."""
        if not self.expected or not version or version == self.expected or version in self._warned:
            return
        if len(self._warned) >= self.max_versions:
            if not self._saturated:
                self._saturated = True
                self.logger.warning(
                    "embeddings from more than %d unexpected perception versions; not warning about more",
                    self.max_versions,
                )
            return
        self._warned.add(version)
        self.logger.warning(
            "embedding from perception %s, but %s was trained on %s embeddings: its output does not "
            "follow this embedding (serve the matching perception checkpoint)",
            version[:128],
            self.consumer,
            self.expected,
        )

    @property
    def warned(self) -> frozenset[str]:
        """The versions warned about so far."""
        return frozenset(self._warned)
