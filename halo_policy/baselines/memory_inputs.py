"""Per-camera vectors that replace the image features in the memory entries of two baselines:

- `objects` (`sam2act_pp`): every annotated object's box centre in normalised pixels and whether it
  is seen (envs/object_centres.py), flattened: 3 x O numbers per camera.
- `text` (`remember`): the stage-1 VQA text of what the camera sees (`vqa.describe.camera_text`),
  embedded by all-MiniLM-L6-v2 (models/sentence.py): 384 numbers per camera.

Both are computed from the annotations (boxes and pixel counts per object and camera), which stored
episodes hold and the live env renders (`HaloEnv.frame_annotations`), so training and closed loop
see the same inputs. In simulation the annotations come from the segmentation; on real data a
detector would provide them.
"""

from __future__ import annotations

import numpy as np

from halo_policy.envs.base import CAMERAS
from halo_policy.envs.keyframes import MIN_PIXELS

KINDS = ("images", "objects", "text")


def memory_vectors(kind: str, task: str, object_names: list[str], boxes: np.ndarray, pixels: np.ndarray,
                   image_size: int) -> np.ndarray:
    """boxes (F, C, O, 4), pixels (F, C, O) -> (F, C, M) float32 for `kind` 'objects' or 'text'."""
    if kind == "objects":
        from halo_policy.envs.object_centres import object_centres

        centres = object_centres(boxes, pixels, image_size)  # (F, C, O, 3)
        return centres.reshape(*centres.shape[:2], -1)
    if kind == "text":
        from halo_policy.models.sentence import sentence_encoder
        from halo_policy.vqa.describe import camera_text
        from halo_policy.vqa.tasks import profile_for

        profile = profile_for(task)
        words = [profile.object_words(n) for n in object_names]
        seen = (np.asarray(pixels) >= MIN_PIXELS) & (np.asarray(boxes)[..., 0] >= 0)
        texts = [camera_text(cam, words, boxes[f, c], seen[f, c]) for f in range(len(boxes))
                 for c, cam in enumerate(CAMERAS)]
        unique = sorted(set(texts))
        vectors = dict(zip(unique, sentence_encoder().encode(unique).numpy()))
        return np.stack([vectors[t] for t in texts]).reshape(len(boxes), len(CAMERAS), -1).astype(np.float32)
    raise ValueError(f"memory input must be one of {KINDS[1:]}, got {kind!r}")
