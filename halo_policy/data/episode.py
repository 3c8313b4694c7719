"""The in-memory form of one recorded episode: what an env rollout produces and the store writes.

Shapes (T control steps, F recorded frames, C cameras, O annotated objects):

- ``frames[camera]``: uint8 (F, H, W, 3) RGB, rendered at the steps in ``frame_steps`` (F,).
- ``proprio``: float32 (T, P), the observation *before* action t; ``actions``: float32 (T, A).
- ``object_positions``: float32 (T, O, 3) world positions of the annotated objects.
- ``object_boxes``: int16 (F, C, O, 4) pixel boxes (x0, y0, x1, y1), -1 where not visible.
- ``object_pixels``: int32 (F, C, O) visible pixel count of each object (segmentation render).
- ``gripper``: float32 (T,) finger opening in metres.
- ``cue_visible``: bool (F,) whether the task's remembered information is visible in any camera.
- ``events``: list of {"name": str, "step": int} in step order.
- ``hidden``: the task's hidden variable(s), JSON-serialisable (e.g. {"target_slot": 1}).
- ``decision_step``: the control step at which the remembered information decides the action.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np


# names that become parts of paths: cameras (in exports and caches) and feature keys of imported
# datasets take letters, digits, '_', '.', '-', not starting with '.'; a task id (a source's name when
# imported, e.g. "robomimic:lift.hdf5") anything but a path separator or a leading '.'. A received
# episode then cannot name '../x' or an absolute path
SAFE_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,99}")
SAFE_ID = re.compile(r"[^./\\\x00][^/\\\x00]{0,199}")


def check_name(value, what: str, pattern: re.Pattern = SAFE_NAME) -> str:
    """`value` if it is a safe name (`pattern`), else a ValueError naming `what` and the value."""
    if not isinstance(value, str) or not pattern.fullmatch(value):
        rule = ("use letters, digits, '_', '.' and '-' (not first), at most 100 characters" if pattern is SAFE_NAME
                else "no '/', '\\' or leading '.', at most 200 characters")
        raise ValueError(f"{what} {value!r} is not a safe name: {rule}")
    return value


@dataclass
class Episode:
    task: str
    preset: str
    seed: int
    instruction: str
    success: bool
    cameras: list[str]
    frames: dict[str, np.ndarray]
    frame_steps: np.ndarray
    proprio: np.ndarray
    actions: np.ndarray
    object_names: list[str]
    object_positions: np.ndarray
    object_boxes: np.ndarray
    object_pixels: np.ndarray
    gripper: np.ndarray
    cue_visible: np.ndarray
    events: list[dict[str, Any]]
    hidden: dict[str, Any]
    decision_step: int
    reactive: bool = False
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def num_steps(self) -> int:
        return int(self.actions.shape[0])

    @property
    def num_frames(self) -> int:
        return int(self.frame_steps.shape[0])

    def validate(self) -> None:
        """Raise ValueError naming the first field whose shape disagrees with the others."""
        check_name(self.task, "task", SAFE_ID)
        for cam in self.cameras:
            check_name(cam, "camera")
        T, F, C, O = self.num_steps, self.num_frames, len(self.cameras), len(self.object_names)
        expect = {
            "proprio": (self.proprio, (T, None)),
            "object_positions": (self.object_positions, (T, O, 3)),
            "object_boxes": (self.object_boxes, (F, C, O, 4)),
            "object_pixels": (self.object_pixels, (F, C, O)),
            "gripper": (self.gripper, (T,)),
            "cue_visible": (self.cue_visible, (F,)),
        }
        for cam in self.cameras:
            expect[f"frames[{cam}]"] = (self.frames[cam], (F, None, None, 3))
        for name, (arr, shape) in expect.items():
            if arr.ndim != len(shape) or any(s is not None and a != s for a, s in zip(arr.shape, shape)):
                raise ValueError(f"episode field {name!r} has shape {arr.shape}, expected {shape}")
        if set(self.frames) != set(self.cameras):
            raise ValueError(f"episode frames {sorted(self.frames)} do not match cameras {self.cameras}")
