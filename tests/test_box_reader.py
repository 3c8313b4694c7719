"""The policy's box reader (models/box_reader.py): its targets, and that it learns to place objects."""

from __future__ import annotations

import numpy as np
import torch

from halo_policy.models.box_reader import BoxReader, reader_targets
from halo_policy.vqa.families import values_match


def test_look_alikes_fill_their_slots_left_to_right_in_each_frame():
    """cube0 starts right of cube1 and they swap sides in frame 1: the slots follow the places, not
    the indices; a unique object keeps its own slot; an unseen member leaves its slot empty."""
    names = ["cube0", "cube1", "bin"]
    boxes = np.zeros((2, 1, 3, 4), np.int32)
    boxes[0, 0] = [[20, 5, 24, 9], [2, 5, 6, 9], [10, 10, 16, 16]]
    boxes[1, 0] = [[1, 5, 5, 9], [22, 5, 26, 9], [10, 10, 16, 16]]
    visible = np.ones((2, 1, 3), bool)
    visible[1, 0, 1] = False  # cube1 out of view in frame 1
    out, seen = reader_targets(boxes, visible, names, ("cube0", "cube1", "cube2", "bin"), ("cube",))
    assert out[0, 0, 0].tolist() == [2, 5, 6, 9] and out[0, 0, 1].tolist() == [20, 5, 24, 9]
    assert out[1, 0, 0].tolist() == [1, 5, 5, 9] and seen[1, 0].tolist() == [True, False, False, True]
    assert out[:, 0, 3].tolist() == [[10, 10, 16, 16]] * 2 and not seen[:, 0, 2].any()  # cube2: not in this episode


def _scene(rng, n):
    """n 24x24 frames: two red look-alike 6 px squares and a blue one at random places; their boxes."""
    frames = np.full((n, 1, 24, 24, 3), 40, np.uint8)
    boxes = np.zeros((n, 1, 3, 4), np.float32)
    for f in range(n):
        for o, colour in enumerate(([220, 30, 30], [220, 30, 30], [30, 30, 220])):
            x, y = rng.integers(0, 19, 2)
            frames[f, 0, y:y + 6, x:x + 6] = colour
            boxes[f, 0, o] = [x, y, x + 6, y + 6]
    return frames, boxes


def test_the_reader_places_look_alikes_in_new_frames_and_says_what_is_missing():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    slots, stems, names = ("sq0", "sq1", "goal", "lid"), ("sq",), ["sq0", "sq1", "goal"]
    train = [_scene(rng, 40) for _ in range(8)]
    targets = [reader_targets(b, np.ones(b.shape[:3], bool), names, slots, stems) for _, b in train]
    reader = BoxReader(num_cameras=1, slots=slots, stems=stems, size=24)
    losses = reader.fit([f for f, _ in train], [t[0] for t in targets], [t[1] for t in targets], iters=600, shift=2)
    assert losses["edges_l1"] < 0.5
    frames, boxes = _scene(rng, 60)
    truth, seen = reader_targets(boxes, np.ones(boxes.shape[:3], bool), names, slots, stems)
    read = reader.eval().read(frames)[:, 0]  # (F, 5 * slots)
    said, said_seen = read[:, :16].reshape(-1, 4, 4) * 24, read[:, 16:]
    hits = [values_match("box", said[f, j].tolist(), truth[f, 0, j].tolist()) for f in range(60) for j in range(3)]
    assert np.mean(hits) > 0.6
    # found (two look-alikes drawn over each other are one blob), and the lid is never seen
    assert (said_seen[:, :3] > 0.5).mean() > 0.9 and (said_seen[:, 3] < 0.5).all()
    untrained = BoxReader(num_cameras=1, slots=slots, stems=stems, size=24).eval().read(frames)[:, 0]
    raw = untrained[:, :16].reshape(-1, 4, 4) * 24
    assert np.mean([values_match("box", raw[f, j].tolist(), truth[f, 0, j].tolist())
                    for f in range(60) for j in range(3)]) < 0.2
