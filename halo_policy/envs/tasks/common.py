"""Small pieces shared by the task definitions."""

from __future__ import annotations

import numpy as np

# distinct from the target red, the goal green and the table
DISTRACTOR_COLOURS = [(0.15, 0.35, 0.85, 1), (0.9, 0.75, 0.1, 1), (0.6, 0.2, 0.7, 1), (0.1, 0.7, 0.7, 1),
                      (0.95, 0.5, 0.1, 1), (0.95, 0.95, 0.95, 1)]


def check_positive(config, *names: str) -> None:
    for name in names:
        value = getattr(config, name)
        if not value > 0:
            raise ValueError(f"{type(config).__name__}.{name} must be positive, got {value!r}")


def check_probability(config, *names: str) -> None:
    for name in names:
        value = getattr(config, name)
        if not 0.0 <= value <= 1.0:
            raise ValueError(f"{name} must be a probability in [0, 1], got {value}")


def one_hot(index: int, size: int = 4) -> np.ndarray:
    """Oracle features of a categorical hidden variable (at most `size` options)."""
    out = np.zeros(size, np.float32)
    out[int(index)] = 1.0
    return out


def in_disc(pos, centre, radius: float) -> bool:
    return float(np.hypot(pos[0] - centre[0], pos[1] - centre[1])) < radius


def check_ranges(config, *names: str) -> None:
    """Each named field must be a (low, high) pair of non-negative steps with low <= high."""
    for name in names:
        value = getattr(config, name)
        if len(value) != 2 or not 0 <= value[0] <= value[1]:
            raise ValueError(f"{type(config).__name__}.{name} must be an increasing (low, high) pair, got {value!r}")
