"""The policy's box reader (`PolicyConfig.box_reader`, models/box_reader.py) around training: its slots
from the data, its fit on the training episodes' annotated boxes, and each frame read once.

The reader is frozen once fitted, so every recorded frame is read once up front (`attach_box_reads`);
the policy's batches then carry the reads, not the frames, and an epoch costs what it did without it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from halo_policy.data.store import DatasetStore
from halo_policy.envs.base import CAMERAS
from halo_policy.models.box_reader import reader_targets


def episode_descriptions(data_dir, indices):
    """The annotation descriptions (vqa/describe.py) of the episodes `indices`; a clear error for an
    episode without object annotations."""
    from halo_policy.vqa.describe import AnnotationDescriber

    store, describer = DatasetStore(data_dir), AnnotationDescriber()
    out = []
    for i in indices:
        with store.open_episode(i) as ep:
            if not ep.object_names:
                raise ValueError(f"{store.episode_path(i)}: the episode has no object annotations, which the "
                                 "box reader is fitted on (PolicyConfig.box_reader); train without it")
            out.append(describer.describe(ep, i))
    return out


def box_reader_slots(data_dir, indices) -> dict:
    """The PolicyConfig fields a box reader takes from the data: every annotated object (first-seen
    order over the episodes `indices`) and the task's look-alike stems."""
    from halo_policy.vqa.tasks import profile_for

    descs = episode_descriptions(data_dir, indices)
    names = tuple(dict.fromkeys(n for d in descs for n in d.object_names))
    return {"box_reader_objects": names, "box_reader_stems": tuple(profile_for(descs[0].task).numbered_by_place)}


def _targets(config, data_dir, episodes) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per episode, the reader's slot boxes and visibility from its annotations (`reader_targets`)."""
    return [reader_targets(d.boxes, d.visible, d.object_names, config.box_reader_objects, config.box_reader_stems)
            for d in episode_descriptions(data_dir, [e.index for e in episodes])]


def fit_box_reader(policy, data_dir, episodes, seed: int, progress: bool = False) -> dict:
    """Fit `policy.box_reader` on `episodes` (train/dataset.EpisodeArrays holding their frames) and
    return its final losses; it stays frozen afterwards."""
    c, reader = policy.config, policy.box_reader
    boxes, seen = zip(*_targets(c, data_dir, episodes))
    reader.requires_grad_(True)
    try:
        return reader.fit([e.pixels for e in episodes], list(boxes), list(seen), c.box_reader_iters, c.box_reader_shift,
                          seed=seed, progress=progress)
    finally:
        reader.requires_grad_(False)


def attach_box_reads(policy, episodes) -> None:
    """Read every episode's frames with the frozen reader into `box_reads`, and drop the frames."""
    policy.box_reader.eval()
    for e in episodes:
        if e.pixels is None:
            raise ValueError(f"episode {e.index}: no frames loaded for the box reader")
        e.box_reads, e.pixels = policy.box_reader.read(e.pixels), None


def box_read_accuracy(policy, data_dir: Path, episodes) -> dict:
    """How well the reader places the slots in `episodes` (with `box_reads`): per camera, the share of
    visible slots whose read box is within IoU 0.5 (eval-vqa's rule), overall and per slot, and the
    share of visibility called right."""
    from halo_policy.vqa.families import values_match

    c, R = policy.config, len(policy.config.box_reader_objects)
    targets = _targets(c, data_dir, episodes)
    out = {}
    for ci, camera in enumerate(CAMERAS):
        hits, called = {name: [] for name in c.box_reader_objects}, []
        for (boxes, seen), e in zip(targets, episodes):
            read = e.box_reads[:, ci]
            said, said_seen = read[:, :4 * R].reshape(-1, R, 4) * c.box_reader_size, read[:, 4 * R:] >= 0.5
            called.append((said_seen == seen[:, ci]).ravel())
            for i, j in zip(*np.nonzero(seen[:, ci])):
                hits[c.box_reader_objects[j]].append(values_match("box", said[i, j].tolist(), boxes[i, ci, j].tolist()))
        every = [h for slot in hits.values() for h in slot]
        out[camera] = {"box_iou50": round(float(np.mean(every)), 3) if every else None,
                       "visibility": round(float(np.concatenate(called).mean()), 3),
                       "slots": {name: round(float(np.mean(h)), 3) for name, h in hits.items() if h}}
    return out
