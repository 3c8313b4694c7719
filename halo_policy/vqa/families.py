"""Question families: what can be asked about an episode, its true answer, and how answers are matched.

A :class:`Question` is the structured form of one question. :func:`truth` computes its answer from an
:class:`~halo_policy.vqa.describe.EpisodeDescription` (None where there is none: the answer "N/A"),
:func:`format_answer` writes that answer as the short string a text head learns to decode, and
:func:`answer_matches` scores any predicted string against a recorded pair (exact for counts and
words, IoU >= 0.5 for boxes, overlap for time frames).

Families (the paper's five) and their kinds:

=============  ==============================================================  ===========
family         kind: what is asked                                             answer type
=============  ==============================================================  ===========
counting       visible_count: objects of a kind seen by a camera in frame s    count
               event_count: how many times an event had happened by frame s    count
               phase_length: how many frames an interval had lasted by frame s count
               elapsed: how many frames had passed since an event by frame s   count
location       box: one object's box in frame s and camera c                   box
               boxes: the boxes of every object of a kind, left to right       boxes
events         events_so_far: the task events up to frame s                    events
               event_by: whether an event had happened by frame s              yes/no
time_frame     event_time: the frames around an event (asked at frame t)       frames
               phase: the frames an interval between two events lasted so far  frames
relation       left_right / above_below: two objects in frame s, camera c      relation
               nearest: which object of a kind was nearest another one         object
=============  ==============================================================  ===========
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from halo_policy.answers import BOX_IOU, RELATION_WORDS, format_box
from halo_policy.vqa.describe import EpisodeDescription
from halo_policy.vqa.tasks import TaskProfile, event_words

FAMILIES = ("counting", "location", "events", "time_frame", "relation")
ANSWER_TYPES = {
    "visible_count": "count", "event_count": "count", "phase_length": "count", "elapsed": "count",
    "box": "box", "boxes": "boxes",
    "events_so_far": "events", "event_by": "yesno", "event_time": "frames", "phase": "frames",
    "left_right": "relation", "above_below": "relation", "nearest": "object",
}
EVENT_KINDS = frozenset({"event_count", "events_so_far", "event_by", "event_time", "phase", "phase_length",
                         "elapsed"})
NA = "N/A"
RELATION_MARGIN = 3  # pixels between box centres for left/right or above/below to be asked
NEAREST_MARGIN = 2.0  # pixels by which the nearest object must beat the second nearest
CAMERA_WORDS = {"agentview": "agent-view", "wrist": "wrist"}
ORDINALS = ("first", "second", "third", "fourth", "fifth", "sixth", "seventh", "eighth")


@dataclass(frozen=True)
class Question:
    """One question in structured form; ``frame`` is the frame it refers to (frame s, or t for "so far")."""

    family: str
    kind: str
    frame: int
    camera: str | None = None
    objects: tuple[str, ...] = ()  # the objects asked about (for boxes: the kind's members)
    events: tuple[str, ...] = ()  # counted events; (start, end) of a phase; the event of event_time, event_by
    occurrence: int = 0  # event_time: which occurrence of ``events[0]`` (0 = first)

    @property
    def answer_type(self) -> str:
        return ANSWER_TYPES[self.kind]

    def spec(self) -> dict[str, Any]:
        """JSON form stored with each pair (enough to recompute the answer)."""
        return {"kind": self.kind, "frame": self.frame, "camera": self.camera, "objects": list(self.objects),
                "events": list(self.events), "occurrence": self.occurrence}


# ----------------------------------------------------------------------------- ground truth


def _centre(box: list[int]) -> tuple[float, float]:
    return (box[0] + box[2]) / 2, (box[1] + box[3]) / 2


def _occurrence_step(desc: EpisodeDescription, name: str, occurrence: int) -> int | None:
    steps = [e.step for e in desc.events if e.name == name]
    return steps[occurrence] if occurrence < len(steps) else None


def truth(desc: EpisodeDescription, q: Question, frame: int | None = None) -> Any:
    """The answer to ``q`` asked about ``frame`` (default: the frame it names); None where there is none."""
    s = q.frame if frame is None else frame
    k, cam = q.kind, q.camera
    if k == "visible_count":
        return sum(desc.is_visible(s, cam, o) for o in q.objects)
    if k == "event_count":
        return sum(e.name in q.events for e in desc.events_until(s))
    if k == "box":
        return desc.box(s, cam, q.objects[0]) if desc.is_visible(s, cam, q.objects[0]) else None
    if k == "boxes":
        # listed as the frame shows them (by centre, left to right, then top to bottom), not by name: the
        # question names no member, so the order is the image's; by index it needs every block tracked
        boxes = [desc.box(s, cam, o) for o in q.objects if desc.is_visible(s, cam, o)]
        return sorted(boxes, key=_centre) or None
    if k == "events_so_far":
        return [e.name for e in desc.events_until(s)] or None
    if k == "event_by":  # a "no" is an answer too: the episode's timing is what is asked
        return "yes" if any(e.name == q.events[0] for e in desc.events_until(s)) else "no"
    if k == "event_time":
        step = _occurrence_step(desc, q.events[0], q.occurrence)
        if step is None or step > desc.step(s):
            return None  # not happened yet when asked
        return [desc.last_frame_at(step), desc.first_frame_at(step)]
    if k == "elapsed":  # frames from the first frame after the event's first occurrence to frame s
        step = _occurrence_step(desc, q.events[0], 0)
        return None if step is None or step > desc.step(s) else s - desc.first_frame_at(step)
    if k in ("phase", "phase_length"):
        start = _occurrence_step(desc, q.events[0], 0)
        if start is None or start > desc.step(s):
            return None
        first = desc.first_frame_at(start)
        end = _occurrence_step(desc, q.events[1], 0) if len(q.events) > 1 else None
        last = s if end is None or end > desc.step(s) else desc.last_frame_at(end - 1)
        if first > last:
            return None
        return [first, last] if k == "phase" else last - first + 1
    if k in ("left_right", "above_below"):
        a, b = q.objects
        if not (desc.is_visible(s, cam, a) and desc.is_visible(s, cam, b)):
            return None
        axis = 0 if k == "left_right" else 1
        d = _centre(desc.box(s, cam, a))[axis] - _centre(desc.box(s, cam, b))[axis]
        if abs(d) < RELATION_MARGIN:
            return None
        return RELATION_WORDS[2 * axis + (d > 0)]
    if k == "nearest":
        anchor, *members = q.objects
        if not desc.is_visible(s, cam, anchor):
            return None
        ax, ay = _centre(desc.box(s, cam, anchor))
        dist = sorted((math.hypot(mx - ax, my - ay), m) for m in members if desc.is_visible(s, cam, m)
                      for mx, my in [_centre(desc.box(s, cam, m))])
        if not dist or (len(dist) > 1 and dist[1][0] - dist[0][0] < NEAREST_MARGIN):
            return None
        return dist[0][1]
    raise ValueError(f"unknown question kind {k!r}")


def memory_dependence(desc: EpisodeDescription, q: Question, query_frame: int) -> int:
    """0: the query frame alone answers it (or there is no answer); 1: partly (what is asked is in view
    now, changed since); 2: fully.

    An event answer depends on memory when an event it rests on happened before the query frame; a
    visual answer when asking the same about the query frame would give another answer.
    """
    if q.kind in EVENT_KINDS:
        value = truth(desc, q)
        if value is None:
            return 0
        if q.answer_type == "frames":
            return 2 if value[0] < query_frame else 0
        if q.kind == "event_by":  # yes or no, memory tells it once the event came before the query frame
            first = _occurrence_step(desc, q.events[0], 0)
            return 2 if first is not None and first < desc.step(query_frame) else 0
        before = min(desc.step(q.frame), desc.step(query_frame) - 1)
        used = [e for e in desc.events if e.step <= before and (q.kind == "events_so_far" or e.name in q.events)]
        return 2 if used else 0
    then, now = truth(desc, q), truth(desc, q, query_frame)
    if then is None or values_match(q.answer_type, now, then):
        return 0
    in_view = [o for o in q.objects if desc.is_visible(query_frame, q.camera, o)]
    return 1 if in_view else 2


# ----------------------------------------------------------------------------- answers as text


def format_answer(q: Question, value: Any, profile: TaskProfile) -> str:
    if value is None:
        return NA
    t = q.answer_type
    if t == "count":
        return str(int(value))
    if t == "box":
        return format_box(value)
    if t == "boxes":
        return ", ".join(format_box(b) for b in value)
    if t == "frames":
        return f"frame {value[0]}" if value[0] == value[1] else f"frames {value[0]}-{value[1]}"
    if t == "events":
        return format_events(value)
    if t == "object":
        return profile.object_words(value)
    return str(value)  # relation words


def format_events(names: list[str]) -> str:
    """Concise: runs of one event collapse, ``["stored_block"] * 2 + ["button_pressed"]`` ->
    "stored block x2, button pressed"."""
    runs: list[list] = []
    for n in names:
        if runs and runs[-1][0] == n:
            runs[-1][1] += 1
        else:
            runs.append([n, 1])
    return ", ".join(event_words(n) + (f" x{c}" if c > 1 else "") for n, c in runs)


def parse_answer(answer_type: str, text: str) -> Any:
    """The value a short answer string states (None for "N/A"); ValueError if it is not of that type."""
    text = text.strip()
    if text.upper() == NA:
        return None
    if answer_type == "count":
        return int(text)
    if answer_type in ("box", "boxes"):
        nums = [int(v) for v in text.replace("[", " ").replace("]", " ").replace(",", " ").split()]
        if not nums or len(nums) % 4 or (answer_type == "box" and len(nums) != 4):
            raise ValueError(f"not a box answer: {text!r}")
        boxes = [nums[i:i + 4] for i in range(0, len(nums), 4)]
        return boxes[0] if answer_type == "box" else boxes
    if answer_type == "frames":
        words = text.lower().removeprefix("frames").removeprefix("frame").strip()
        a, _, b = words.partition("-")
        return [int(a), int(b or a)]
    return text.lower()


def box_iou(a, b) -> float:
    ix = max(0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def values_match(answer_type: str, got: Any, want: Any) -> bool:
    """Whether two answer values agree under the type's rule (both None: agree)."""
    if got is None or want is None:
        return got is None and want is None
    if answer_type == "box":
        return box_iou(got, want) >= BOX_IOU
    if answer_type == "boxes":
        return len(got) == len(want) and all(box_iou(g, w) >= BOX_IOU for g, w in zip(got, want))
    if answer_type == "frames":
        return got[0] <= want[1] and want[0] <= got[1]  # the two intervals overlap
    return got == want


def answer_matches(answer_type: str, predicted: str, answer: str) -> bool:
    """Score a predicted string against a recorded answer: exact for counts and words, IoU >= 0.5 per box
    (in order), overlap for time frames; a prediction that does not parse is wrong."""
    if answer_type in ("count", "box", "boxes", "frames"):
        try:
            return values_match(answer_type, parse_answer(answer_type, predicted), parse_answer(answer_type, answer))
        except ValueError:
            return False
    return " ".join(predicted.lower().split()) == " ".join(answer.lower().split())
