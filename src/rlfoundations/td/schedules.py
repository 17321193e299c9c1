"""Schedules of exploration (epsilon, temperature) and step sizes over episodes.

    constant      x_k = start
    linear        x_k = start + (end - start) min(k / over, 1)
    exponential   x_k = max(end, start decay^k)

k counts a run's finished episodes, so each of N runs follows its own schedule.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np


@dataclass(frozen=True)
class Schedule:
    """A value per episode index k: ``kind`` with ``start``, ``end``, ``over`` episodes
    (linear) or a ``decay`` factor per episode (exponential, floored at ``end``)."""

    start: float
    kind: Literal["constant", "linear", "exponential"] = "constant"
    end: float = 0.0
    over: int = 1
    decay: float = 0.99

    def __post_init__(self) -> None:
        for name in ("start", "end", "decay"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"schedule {name} must be finite, got {getattr(self, name)}")
        if self.kind not in ("constant", "linear", "exponential"):
            raise ValueError(f"schedule kind must be constant, linear or exponential, got "
                             f"{self.kind!r}")
        if self.over < 1:
            raise ValueError(f"schedule over must be >= 1 episode, got {self.over}")
        if not 0.0 < self.decay <= 1.0:
            raise ValueError(f"schedule decay must be in (0, 1], got {self.decay}")

    def __call__(self, k: np.ndarray) -> np.ndarray:
        """The values at episode indices ``k`` (any shape)."""
        k = np.asarray(k, dtype=np.float64)
        if self.kind == "constant":
            return np.full(k.shape, self.start)
        if self.kind == "linear":
            return self.start + (self.end - self.start) * np.minimum(k / self.over, 1.0)
        return np.maximum(self.end, self.start * self.decay ** k)

    def __str__(self) -> str:
        """The text that :meth:`parse` reads back."""
        if self.kind == "constant":
            return f"{self.start:g}"
        last = self.over if self.kind == "linear" else f"{self.decay:g}"
        return f"{self.kind}:{self.start:g}:{self.end:g}:{last}"

    @classmethod
    def parse(cls, text: str | float | Schedule) -> Schedule:
        """``0.1`` (constant), ``linear:1.0:0.05:200`` (start, end, over) or
        ``exponential:1.0:0.01:0.99`` (start, floor, decay)."""
        if isinstance(text, Schedule):
            return text
        if isinstance(text, int | float):
            return cls(float(text))
        parts = str(text).split(":")
        try:
            if len(parts) == 1:
                return cls(float(parts[0]))
            if parts[0] == "linear" and len(parts) == 4:
                return cls(float(parts[1]), "linear", float(parts[2]), int(parts[3]))
            if parts[0] == "exponential" and len(parts) == 4:
                return cls(float(parts[1]), "exponential", float(parts[2]),
                           decay=float(parts[3]))
        except ValueError as exc:
            raise ValueError(f"schedule {text!r}: {exc}") from None
        raise ValueError(f"schedule {text!r}: expected a number, linear:START:END:EPISODES "
                         "or exponential:START:FLOOR:DECAY")
