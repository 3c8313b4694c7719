"""Stage (ii) offline: questions and answers synthesised from the structured description, deterministically.

Query frames are drawn uniformly, with replacement, over all of an episode's recorded frames (never
biased to its start). Each draw asks ONE question: a family drawn uniformly, then what it asks about
(camera, objects, the frame s <= t it refers to, an event) drawn at random, written with one of several
phrasings. A draw repeating a question already asked at the same query frame, or finding nothing to
ask, is dropped. The answer is computed from the description; "N/A" where there is none (the judge
filters those, as the paper's did).
"""

from __future__ import annotations

import bisect
import random
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from halo_policy.vqa.describe import EpisodeDescription
from halo_policy.vqa.families import (
    CAMERA_WORDS, FAMILIES, ORDINALS, Question, format_answer, memory_dependence, truth,
)
from halo_policy.vqa.tasks import TaskProfile

DRAWS_PER_QUESTION = 4  # query frames drawn per wanted question before an episode is taken as exhausted
AIM = 0.8  # chance that the writer aims at a memory-dependent, task-relevant question (see synthesize)
AIM_TRIES = 4
PAST_BIAS = 0.8  # chance that a question refers to a frame before the query frame
VISIBLE_BIAS = 0.9  # location: chance of referring to a frame where the object is visible

PHRASES: dict[str, tuple[str, ...]] = {
    "visible_count": ("In the {cam} camera, how many {cat} were visible in frame {s}?",
                      "How many {cat} could the {cam} camera see in frame {s}?",
                      "Count the {cat} visible in the {cam} camera in frame {s}."),
    "event_count": ("How many {what} by frame {s}?", "By frame {s}, how many {what}?",
                    "Up to frame {s}, how many {what}?"),
    "box": ("What was the location of the {obj} in frame {s} in the {cam} camera?",
            "Where was the {obj} in the {cam} camera in frame {s}? Give its bounding box.",
            "In frame {s}, what was the bounding box of the {obj} in the {cam} camera?"),
    "boxes": ("What were the locations of all the {cat} in frame {s} in the {cam} camera?",
              "Give the bounding boxes of all {cat} visible in the {cam} camera in frame {s}."),
    "phase_length": ("By frame {s}, for how many frames {clause}?", "Up to frame {s}, for how many frames {clause}?"),
    "elapsed": ("By frame {s}, how many frames had passed since {clause}?",
                "Up to frame {s}, how many frames had gone by since {clause}?"),
    "events_so_far": ("Which task events had happened up to frame {s}?",
                      "Describe the task events up until frame {s}.",
                      "What had happened in the task by frame {s}?"),
    "event_by": ("By frame {s}, did {clause} yet?", "Did {clause} by frame {s}?", "Up to frame {s}, did {clause}?"),
    "event_time": ("When did {clause}?", "In which frames did {clause}?", "Between which frames did {clause}?"),
    "phase": ("During which frames {clause}, up to frame {s}?", "Up to frame {s}, in which frames {clause}?"),
    "left_right": ("In frame {s}, was the {a} to the left or to the right of the {b} in the {cam} camera?",
                   "In the {cam} camera in frame {s}, was the {a} left or right of the {b}?"),
    "above_below": ("In frame {s}, was the {a} above or below the {b} in the {cam} camera image?",
                    "In the {cam} camera in frame {s}, was the {a} above or below the {b} in the image?"),
    "nearest": ("In frame {s}, which {one} was closest to the {a} in the {cam} camera?",
                "Which {one} was nearest to the {a} in the {cam} camera in frame {s}?"),
}


@dataclass(frozen=True)
class Pair:
    """A synthesised question-answer pair, before judging."""

    query_frame: int
    question: Question
    text: str
    value: object
    answer: str


def _groups(desc: EpisodeDescription, profile: TaskProfile) -> dict[str, tuple[str, ...]]:
    """Kinds of object with at least two members: stem -> names (``cover`` -> cover0, cover1)."""
    out: dict[str, list[str]] = {}
    for n in desc.object_names:
        out.setdefault(profile.category(n), []).append(n)
    return {k: tuple(v) for k, v in out.items() if len(v) >= 2}


class _Sampler:
    """Draws one Question for a query frame; ``None`` when the drawn family has nothing to ask there."""

    def __init__(self, desc: EpisodeDescription, profile: TaskProfile, rng: random.Random) -> None:
        self.desc, self.profile, self.rng = desc, profile, rng
        self.groups = _groups(desc, profile)
        self.group_stems = sorted(self.groups)
        present = {e.name for e in desc.events}
        self.phases = [p for p in profile.phases if p.start in present]
        self.counted = list(profile.counted.values())
        self.elapsed = [e for e in profile.elapsed if e in present]
        self.event_names = sorted(present)
        # (camera, object) -> the frames it is visible in, ascending (location questions aim at those)
        self.seen = {(c, o): np.flatnonzero(desc.visible[:, ci, oi]).tolist()
                     for ci, c in enumerate(desc.cameras) for oi, o in enumerate(desc.object_names)}
        self.draw: dict[str, Callable[[int], Question | None]] = {
            "counting": self._counting, "location": self._location, "events": self._events,
            "time_frame": self._time_frame, "relation": self._relation,
        }

    def pick(self, seq):
        return seq[int(self.rng.random() * len(seq))]  # randrange's checks cost more than the draw

    def _camera(self) -> str:
        return self.pick(self.desc.cameras)

    def _frame_upto(self, t: int) -> int:
        """A frame s <= t, before t with probability PAST_BIAS: questions are about the past."""
        r = self.rng.random
        return int(r() * t) if t and r() < PAST_BIAS else int(r() * (t + 1))

    def _counting(self, t: int) -> Question | None:
        kinds = [k for k, ok in (("event_count", self.counted), ("phase_length", self.phases),
                                 ("visible_count", self.groups), ("elapsed", self.elapsed)) if ok]
        if not kinds:
            return None
        kind, s = self.pick(kinds), self._frame_upto(t)
        if kind == "event_count":
            return Question("counting", kind, s, events=self.pick(self.counted))
        if kind == "phase_length":
            return Question("counting", kind, s, events=self.pick(self.phases).events)
        if kind == "elapsed":
            return Question("counting", kind, s, events=(self.pick(self.elapsed),))
        return Question("counting", kind, s, self._camera(), self.groups[self.pick(self.group_stems)])

    def _location(self, t: int) -> Question | None:
        cam = self._camera()
        if self.groups and self.rng.random() < 0.3:
            stem = self.pick(self.group_stems)
            return Question("location", "boxes", self._frame_upto(t), cam, self.groups[stem])
        name = self.pick(self.desc.object_names)
        frames = self.seen[cam, name]
        seen = bisect.bisect_left(frames, t + (t == 0 or self.rng.random() >= PAST_BIAS))  # those before t (or <= t)
        s = frames[int(self.rng.random() * seen)] if seen and self.rng.random() < VISIBLE_BIAS else self._frame_upto(t)
        return Question("location", "box", s, cam, (name,))

    def _events(self, t: int) -> Question | None:
        if not self.desc.events:
            return None
        # half ask about one event: in a task of few events (HeatStove's two) the whole list is nearly
        # fixed by the frame, while when each event came differs from episode to episode
        if self.rng.random() < 0.5:
            return Question("events", "event_by", self._frame_upto(t), events=(self.pick(self.event_names),))
        return Question("events", "events_so_far", self._frame_upto(t))

    def _time_frame(self, t: int) -> Question | None:
        if self.phases and self.rng.random() < 0.5:
            events = self.pick(self.phases).events  # before the frame: the draws keep their order
            return Question("time_frame", "phase", self._frame_upto(t), events=events)
        if not self.desc.events:
            return None
        i = int(self.rng.random() * len(self.desc.events))
        name = self.desc.events[i].name
        occurrence = sum(e.name == name for e in self.desc.events[:i])
        return Question("time_frame", "event_time", t, events=(name,), occurrence=occurrence)

    def _relation(self, t: int) -> Question | None:
        s, cam = self._frame_upto(t), self._camera()
        in_view = self.desc.visible_names(s, cam)
        if len(in_view) < 2:
            return None
        groups = [g for g in self.group_stems if sum(m in in_view for m in self.groups[g]) >= 2]
        if groups and self.rng.random() < 0.4:
            stem = self.pick(groups)
            anchors = [n for n in in_view if n not in self.groups[stem]]
            if anchors:
                return Question("relation", "nearest", s, cam, (self.pick(anchors),) + self.groups[stem])
        i, j = int(self.rng.random() * len(in_view)), int(self.rng.random() * (len(in_view) - 1))
        a, b = in_view[i], in_view[j + (j >= i)]  # two distinct objects
        kind = "left_right" if self.rng.random() < 0.7 else "above_below"
        return Question("relation", kind, s, cam, (a, b))


def _occurrence_words(desc: EpisodeDescription, q: Question) -> str:
    if sum(e.name == q.events[0] for e in desc.events) < 2:
        return ""
    nth = ORDINALS[q.occurrence] if q.occurrence < len(ORDINALS) else f"{q.occurrence + 1}th"
    return f" for the {nth} time"


def phrase(desc: EpisodeDescription, profile: TaskProfile, q: Question, t: int, template: str) -> str:
    """Fill one phrasing template for ``q`` asked at query frame ``t``."""
    words = profile.object_words
    fields = {"s": q.frame, "t": t, "cam": CAMERA_WORDS.get(q.camera or "", q.camera or "")}
    if q.kind in ("visible_count", "boxes"):
        fields["cat"] = profile.category_words(profile.category(q.objects[0]))
    elif q.kind == "event_count":
        fields["what"] = next(w for w, names in profile.counted.items() if names == q.events)
    elif q.kind == "box":
        fields["obj"] = words(q.objects[0])
    elif q.kind == "event_time":
        fields["clause"] = profile.event_question(q.events[0]) + _occurrence_words(desc, q)
    elif q.kind == "event_by":
        fields["clause"] = profile.event_question(q.events[0])
    elif q.kind == "elapsed":
        fields["clause"] = profile.elapsed[q.events[0]]
    elif q.kind in ("phase", "phase_length"):
        fields["clause"] = next(p.words for p in profile.phases if p.start == q.events[0])
    elif q.kind == "nearest":
        fields["a"], fields["one"] = words(q.objects[0]), profile.category_words(profile.category(q.objects[1]))[:-1]
    elif q.kind in ("left_right", "above_below"):
        fields["a"], fields["b"] = words(q.objects[0]), words(q.objects[1])
    return template.format(**fields)


def _worth_asking(desc: EpisodeDescription, profile: TaskProfile, q: Question, t: int) -> bool:
    """What a question writer aims for: an answer exists, the task needs it, the query frame alone lacks it."""
    return all(profile.relevant(o) for o in q.objects) and memory_dependence(desc, q, t) > 0


def synthesize(desc: EpisodeDescription, profile: TaskProfile, num_questions: int,
               rng: random.Random) -> list[Pair]:
    """Up to ``num_questions`` distinct pairs for one episode (fewer when the episode runs out of them).

    Like an LLM told to write memory questions, the writer aims: with probability :data:`AIM` it
    redraws (family and all, up to :data:`AIM_TRIES` times) a question that is "N/A", about a distractor, or answered
    by the query frame alone; otherwise, and when its tries run out, it keeps what it drew and leaves
    the verdict to the judge.
    """
    sampler = _Sampler(desc, profile, rng)
    draws = [sampler.draw[f] for f in FAMILIES]  # a family drawn uniformly
    seen: set[tuple[int, Question]] = set()
    pairs: list[Pair] = []
    for _ in range(num_questions * DRAWS_PER_QUESTION):
        if len(pairs) == num_questions:
            break
        t = int(rng.random() * desc.num_frames)
        q, fresh = None, False  # the last question drawn, and whether it is new at this frame
        for _ in range(AIM_TRIES if rng.random() < AIM else 1):
            drawn = draws[int(rng.random() * len(draws))](t)
            if drawn is not None:
                q, fresh = drawn, (t, drawn) not in seen
                if fresh and _worth_asking(desc, profile, q, t):
                    break
        if not fresh:
            continue
        seen.add((t, q))
        value = truth(desc, q)
        text = phrase(desc, profile, q, t, sampler.pick(PHRASES[q.kind]))
        pairs.append(Pair(t, q, text, value, format_answer(q, value, profile)))
    return pairs
