"""What a drill tried, what held, and the figures behind it."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["Claim", "DrillReport"]


@dataclass
class Claim:
    """One promise a drill checked.

    Attributes:
        text: the promise, e.g. ``"token gone within 1 s of SIGSTOP"``.
        held: whether it held.
        detail: what was measured (figures with units).
    """

    text: str
    held: bool
    detail: str = ""


@dataclass
class DrillReport:
    """A drill's outcome.

    Attributes:
        name: the drill (``"stop"``, ``"fuzz"``, ...).
        tried: what was done, one line each.
        claims: the promises checked.
        figures: the measured numbers (SI units in the keys).
    """

    name: str
    tried: list[str] = field(default_factory=list)
    claims: list[Claim] = field(default_factory=list)
    figures: dict[str, Any] = field(default_factory=dict)

    def check(self, text: str, held: bool, detail: str = "") -> bool:
        """Record one claim; returns ``held``."""
        self.claims.append(Claim(text, bool(held), detail))
        return bool(held)

    @property
    def held(self) -> bool:
        """Whether every claim held (and there was at least one)."""
        return bool(self.claims) and all(c.held for c in self.claims)

    def render(self) -> str:
        """The human-readable report."""
        lines = [f"drill {self.name}:"]
        lines += [f"  tried: {t}" for t in self.tried]
        for c in self.claims:
            lines.append(
                f"  [{'held' if c.held else 'FAILED'}] {c.text}" + (f": {c.detail}" if c.detail else "")
            )
        lines.append(f"  => {'all held' if self.held else 'NOT all held'}")
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (``held`` included)."""
        return {**asdict(self), "held": self.held}

    def write_json(self, path: str | Path) -> None:
        """Write :meth:`to_dict` to ``path`` (folders made as needed)."""
        out = Path(path)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(self.to_dict(), indent=2) + "\n")
