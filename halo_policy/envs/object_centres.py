"""Object-centric memory inputs for the `sam2act_pp` baseline: per frame, camera and annotated
object, the box centre in normalised pixel coordinates and whether the object is seen.

In simulation they come from the privileged segmentation (standing in for a detector or SAM 2 on
real data). Stored episodes (`object_boxes`, `object_pixels`) and the live env
(`HaloEnv.frame_annotations`) give the same numbers.
"""

from __future__ import annotations

import numpy as np

from halo_policy.envs.keyframes import MIN_PIXELS


def object_centres(boxes: np.ndarray, pixels: np.ndarray, image_size: int) -> np.ndarray:
    """boxes (..., O, 4) as (x0, y0, x1, y1), -1 when unseen; pixels (..., O) -> (..., O, 3):
    centre x, centre y in [0, 1], and 1.0 where the object covers at least MIN_PIXELS pixels."""
    boxes = np.asarray(boxes, np.float32)
    seen = (np.asarray(pixels) >= MIN_PIXELS) & (boxes[..., 0] >= 0)
    cx = (boxes[..., 0] + boxes[..., 2]) / (2 * image_size)
    cy = (boxes[..., 1] + boxes[..., 3]) / (2 * image_size)
    out = np.stack([cx, cy, np.ones_like(cx)], axis=-1) * seen[..., None]
    return out.astype(np.float32)
