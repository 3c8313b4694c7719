"""Stage (i), trajectory to text: per frame and camera the visible objects with 2-D boxes, plus events.

A :class:`Describer` turns one recorded episode into an :class:`EpisodeDescription`. In simulation
:class:`AnnotationDescriber` reads the privileged annotations (segmentation boxes and pixel counts,
the task's event log), standing in for the paper's grounded detector and activity captioner. For real
data, implement ``describe`` with a detector (boxes per frame and camera) and a VLM (events with steps)
and everything downstream is unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np

from halo_policy.answers import format_box, split_index
from halo_policy.data.store import DatasetError, EpisodeReader
from halo_policy.vqa.tasks import TaskProfile, event_words

MIN_PIXELS = 4  # an object covering fewer pixels than this counts as not visible


@dataclass(frozen=True)
class EventMark:
    name: str
    step: int


@dataclass
class EpisodeDescription:
    """What the question writer and the judge may know about one episode (F frames, C cameras, O objects)."""

    episode: int
    task: str
    instruction: str
    cameras: list[str]
    object_names: list[str]
    frame_steps: np.ndarray  # (F,) control step of each frame
    boxes: np.ndarray  # (F, C, O, 4) int pixel boxes (x0, y0, x1, y1), meaningful where visible
    visible: np.ndarray  # (F, C, O) bool
    events: list[EventMark]  # in step order

    def __post_init__(self) -> None:
        # plain-Python views for the question families' per-item lookups (numpy scalars are slow there)
        self._cam = {c: i for i, c in enumerate(self.cameras)}
        self._obj = {n: i for i, n in enumerate(self.object_names)}
        self._visible = self.visible.tolist()
        self._boxes = self.boxes.tolist()
        self._steps = self.frame_steps.tolist()

    @property
    def num_frames(self) -> int:
        return int(self.frame_steps.shape[0])

    def camera_index(self, camera: str) -> int:
        return self._cam[camera]

    def is_visible(self, frame: int, camera: str, name: str) -> bool:
        return self._visible[frame][self._cam[camera]][self._obj[name]]

    def box(self, frame: int, camera: str, name: str) -> list[int]:
        """The (x0, y0, x1, y1) box of ``name``; meaningful only where :meth:`is_visible`."""
        return list(self._boxes[frame][self._cam[camera]][self._obj[name]])

    def step(self, frame: int) -> int:
        """The control step at which ``frame`` was recorded."""
        return self._steps[frame]

    def visible_names(self, frame: int, camera: str) -> list[str]:
        return [n for n, v in zip(self.object_names, self._visible[frame][self._cam[camera]]) if v]

    def events_until(self, frame: int) -> list[EventMark]:
        """Events that had happened when ``frame`` was recorded (step <= the frame's step)."""
        step = self._steps[frame]
        return [e for e in self.events if e.step <= step]

    def first_frame_at(self, step: int) -> int:
        """First frame recorded at or after ``step``; ``num_frames`` if there is none."""
        return int(np.searchsorted(self.frame_steps, step, side="left"))

    def last_frame_at(self, step: int) -> int:
        """Last frame recorded at or before ``step``; -1 if there is none."""
        return int(np.searchsorted(self.frame_steps, step, side="right")) - 1

    # -- text for LLM prompts

    def event_summary(self) -> str:
        if not self.events:
            return "no task events were recorded"
        lines = []
        for e in self.events:
            f = min(self.first_frame_at(e.step), self.num_frames - 1)
            lines.append(f"- frame {f} (step {e.step}): {event_words(e.name)}")
        return "\n".join(lines)

    def frame_lines(self, profile: TaskProfile) -> str:
        """One line per frame: ``frame 3 (step 24) | agentview: cover 0 [18, 21, 26, 31] | wrist: none``."""
        names = [profile.object_words(n) for n in self.object_names]
        lines = []
        for f in range(self.num_frames):
            parts = [f"frame {f} (step {int(self.frame_steps[f])})"]
            parts += [camera_text(cam, names, self.boxes[f, c], self.visible[f, c]) for c, cam in enumerate(self.cameras)]
            lines.append(" | ".join(parts))
        return "\n".join(lines)


def number_by_place(desc: EpisodeDescription, stems: tuple[str, ...], camera: str = "agentview") -> EpisodeDescription:
    """``desc`` with the members of each stem in ``stems`` renumbered left to right (then top to bottom)
    by their box centre in the first frame where ``camera`` sees them; members it never sees come last,
    in index order. Events that name a member (``placed_on_plate2``) follow the new numbers.

    Look-alike objects at places drawn per episode (plates of random colours in random slots, blocks
    scattered at random) carry an index nothing in view shows; "plate 0" must mean something a policy
    can see, so here it is the leftmost plate.
    """
    if not stems:
        return desc
    cam = desc.cameras.index(camera) if camera in desc.cameras else 0
    source = list(range(len(desc.object_names)))  # position -> the position whose annotations move there
    renamed: dict[tuple[str, int], int] = {}  # (stem, old index) -> new index
    for stem in stems:
        members = [(split_index(n)[1], o) for o, n in enumerate(desc.object_names)
                   if split_index(n)[0] == stem and split_index(n)[1] is not None]

        def place(member):
            index, o = member
            seen = np.flatnonzero(desc.visible[:, cam, o])
            if not seen.size:
                return (1, 0.0, 0.0, index)
            x0, y0, x1, y1 = desc.boxes[seen[0], cam, o]
            return (0, (x0 + x1) / 2, (y0 + y1) / 2, index)

        by_index = sorted(members)
        for (new, target), (old, o) in zip(by_index, sorted(members, key=place)):
            source[target] = o
            renamed[stem, old] = new
    events = []
    for e in desc.events:
        stem, index = split_index(e.name)
        owner = next((s for s in stems if stem.endswith(s) and (s, index) in renamed), None)
        events.append(e if owner is None else EventMark(f"{stem}{renamed[owner, index]}", e.step))
    return replace(desc, boxes=desc.boxes[:, :, source], visible=desc.visible[:, :, source], events=events)


def camera_text(camera: str, names: list[str], boxes, visible) -> str:
    """``agentview: cover 0 [18, 21, 26, 31], red block [30, 22, 35, 27]`` (or ``...: none``): what one
    camera sees in one frame; `names` are the objects' words, `boxes` (O, 4), `visible` (O,)."""
    seen = [f"{names[o]} {format_box(boxes[o])}" for o in np.flatnonzero(visible)]
    return f"{camera}: {', '.join(seen) if seen else 'none'}"


class Describer(Protocol):
    """Stage (i): one episode file to its text-ready description."""

    name: str

    def describe(self, reader: EpisodeReader, episode: int) -> EpisodeDescription: ...

    def config(self) -> dict:
        """What shaped the description (recorded in the question file's header)."""
        ...


class AnnotationDescriber:
    """The simulator's privileged annotations as a perfect grounded detector: boxes, visibility, events."""

    name = "annotations"

    def __init__(self, min_pixels: int = MIN_PIXELS) -> None:
        if min_pixels < 1:
            raise ValueError(f"min_pixels must be >= 1, got {min_pixels}")
        self.min_pixels = min_pixels

    def config(self) -> dict:
        return {"describer": self.name, "min_pixels": self.min_pixels}

    def describe(self, reader: EpisodeReader, episode: int) -> EpisodeDescription:
        boxes = reader.read("object_boxes").astype(np.int32)
        pixels = reader.read("object_pixels")
        if not reader.object_names or boxes.size == 0:
            raise DatasetError(f"{reader.path}: no object annotations (object_names is empty); the offline "
                               "describer needs per-frame boxes: record the data with annotations or plug in a "
                               "detector-based Describer")
        visible = (pixels >= self.min_pixels) & (boxes[..., 0] >= 0)
        if not visible.any():
            raise DatasetError(f"{reader.path}: object annotations are empty (no object is visible in any "
                               "frame); nothing to ask about")
        return EpisodeDescription(
            episode=episode, task=reader.task, instruction=reader.instruction, cameras=list(reader.cameras),
            object_names=list(reader.object_names), frame_steps=reader.read("frame_steps").astype(np.int64),
            boxes=boxes, visible=visible,
            events=[EventMark(str(e["name"]), int(e["step"])) for e in reader.events],
        )
