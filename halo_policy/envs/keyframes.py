"""Keyframes for the `hand_designed` memory (MemER-like): rules that choose which frames enter the
long-term memory.

A frame is a keyframe when the set of annotated objects seen by some camera (at least
`MIN_PIXELS` pixels) differs from the previous frame's, or when a task event happened since the
previous frame; the first frame always is. In simulation the rule reads the privileged
segmentation, standing in for a detector on real data. Stored episodes (their `object_pixels` and
`events`) and the live env (`HaloEnv.frame_annotations`) give the same flags.
"""

from __future__ import annotations

import numpy as np

MIN_PIXELS = 4  # as the VQA describer: fewer pixels than this is not "seen"


def visible_set(pixels: np.ndarray) -> frozenset[int]:
    """Annotated-object indices seen by any camera; `pixels` (C, O) counts."""
    return frozenset(np.flatnonzero((np.asarray(pixels) >= MIN_PIXELS).any(axis=0)).tolist())


def keyframes(pixels: np.ndarray, frame_steps: np.ndarray, event_steps) -> np.ndarray:
    """(F,) bool for frames with pixel counts `pixels` (F, C, O) at control steps `frame_steps`."""
    events = np.asarray(sorted(event_steps), dtype=np.int64)
    out = np.zeros(len(frame_steps), bool)
    prev_seen, prev_step = None, -1
    for i, (p, step) in enumerate(zip(pixels, frame_steps)):
        seen = visible_set(p)
        happened = bool(np.any((events > prev_step) & (events <= step)))
        out[i] = prev_seen is None or seen != prev_seen or happened
        prev_seen, prev_step = seen, int(step)
    return out


class KeyframeTracker:
    """The same rule in closed loop, one frame at a time."""

    def __init__(self):
        self.prev_seen, self.prev_step = None, -1

    def __call__(self, pixels: np.ndarray, step: int, event_steps) -> bool:
        seen = visible_set(pixels)
        happened = any(self.prev_step < s <= step for s in event_steps)
        key = self.prev_seen is None or seen != self.prev_seen or happened
        self.prev_seen, self.prev_step = seen, int(step)
        return bool(key)
