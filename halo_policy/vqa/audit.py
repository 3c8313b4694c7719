"""Audit a question file against the simulator's ground truth, independently of the generator's judge.

Any backend's pairs (offline, the openai stage-wise pipeline, the single-prompt baseline) are scored the
same way: the auditor reads only the question and answer TEXT (never ``spec`` or ``value``), works out
what is asked, recomputes the answer from the episode's privileged annotations (object boxes and pixel
counts, frame steps, the event log, read from the HDF5 file), and classifies the pair:

=============  =========================================================================================
verdict        when
=============  =========================================================================================
hallucinated   the question or answer names an object, colour, container, frame or task event that does
               not exist in the episode (``cover 3`` with two covers, a "blue block", a "drawer",
               "frame 57" in a 21-frame episode, "lifted cover 0" when only cover 1 was lifted)
na             the answer is "N/A" (or "none", "unknown"), or the question cannot be answered: the
               auditor cannot tell what is asked, or the object it names is ambiguous ("the cover")
wrong          the answer disagrees with the recomputed truth, does not parse as the asked type, or
               states an answer where there is none (the object was not visible, the event had not yet
               happened at the query frame)
correct        the answer agrees with the truth
=============  =========================================================================================

Matching rules (written here, not taken from :mod:`~halo_policy.vqa.families`): counts exact; a box
IoU >= 0.5 (all boxes of a kind: as a set, one to one); time frames within one frame at each end;
task events as a multiset (order ignored); whether an event had happened by a frame as yes or no;
left/right and above/below by box centres (within 3 pixels either word is accepted); nearest by centre
distance (within 2 pixels of the runner-up either is accepted). A question naming no camera is
answered for any camera (counts: objects seen by either).
Words come from the task profile (:mod:`~halo_policy.vqa.tasks`): object and event names, what is
counted, the phases; everything else is read from the episode file.
"""

from __future__ import annotations

import math
import re
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from halo_policy.answers import split_index
from halo_policy.data.store import DatasetStore, write_json
from halo_policy.vqa.families import FAMILIES
from halo_policy.vqa.io import VQARecord, load_vqa
from halo_policy.vqa.tasks import TaskProfile, event_words, profile_for

VERDICTS = ("correct", "wrong", "hallucinated", "na")
VERDICT_WORDS = {"correct": "correct", "wrong": "wrong", "hallucinated": "hallucinated", "na": "N/A"}
KIND_FAMILY = {"visible_count": "counting", "event_count": "counting", "phase_length": "counting",
               "elapsed": "counting",
               "box": "location", "boxes": "location",
               "events_so_far": "events", "event_by": "events",
               "event_time": "time_frame", "phase": "time_frame",
               "left_right": "relation", "above_below": "relation", "nearest": "relation"}
IOU = 0.5
FRAME_SLACK = 1  # a stated time frame may be off by this many frames at each end
RELATION_TIE = 3  # pixels between centres below which left/right (above/below) is a tie
NEAREST_TIE = 2.0
DEFAULT_MIN_PIXELS = 4

NA_ANSWERS = {"n/a", "na", "none", "unknown", "not applicable", "no answer", "cannot be determined"}
COLOURS = {"red", "green", "blue", "yellow", "purple", "orange", "black", "white", "pink", "brown", "grey",
           "gray", "cyan", "magenta", "violet"}
# objects and containers a writer may name; one the episode does not have is a hallucination
NOUNS = {"block", "cube", "cover", "cup", "mug", "sponge", "plate", "bowl", "bin", "sink", "drawer", "basket",
         "stove", "burner", "button", "mat", "ball", "bottle", "apple", "banana", "towel", "tray", "shelf",
         "cabinet", "lid", "pot", "pan", "jar", "knife", "spoon", "fork", "bag", "container", "door", "tissue",
         "cloth", "toy", "brick", "cylinder", "sphere", "box", "bucket", "kettle", "oven", "microwave",
         "fridge", "carrot", "lemon", "marker", "book"}
ALWAYS = {"robot", "gripper", "hand", "arm", "table", "camera", "image", "scene", "object", "frame", "partner",
          "finger", "wrist", "view"}
NUMBER_WORDS = {w: i for i, w in enumerate("zero one two three four five six seven eight nine ten".split())}
ORDINALS = {w: i for i, w in enumerate(
    "first second third fourth fifth sixth seventh eighth ninth tenth".split())}
SYNONYMS = {
    "raise": "lift", "raised": "lift", "lifting": "lift", "lifts": "lift",
    "place": "put", "placed": "put", "placing": "put", "store": "put", "stored": "put", "storing": "put",
    "drop": "put", "dropped": "put", "add": "put", "added": "put", "adding": "put", "putting": "put", "puts": "put",
    "push": "press", "pushed": "press", "pressing": "press",
    "cube": "block", "cubes": "block",
    "lowered": "lower", "lowering": "lower", "down": "lower",
    "took": "pick", "take": "pick", "taken": "pick", "grab": "pick", "grabbed": "pick", "grasp": "pick",
    "grasped": "pick", "picked": "pick", "picking": "pick", "removed": "pick", "remove": "pick",
    "turned": "turn", "switch": "turn", "switched": "turn", "carried": "carry", "carrying": "carry",
    "went": "go", "gone": "go", "leave": "go", "leaves": "go", "left_scene": "go", "departed": "go",
    "hidden": "hide", "hid": "hide", "covered": "hide",
}
STOPWORDS = {"the", "a", "an", "did", "do", "does", "was", "were", "is", "are", "be", "been", "had", "has", "have",
             "of", "to", "from", "in", "into", "its", "it", "for", "at", "by", "with", "and", "which", "what",
             "when", "where", "how", "time", "times", "frame", "frames", "step", "steps", "camera", "during",
             "between", "that", "this", "there", "their", "after", "before", "until", "up", "out", "over",
             "then", "each", "all", "any", "so", "far", *ORDINALS}


def _stem(word: str) -> str:
    """A crude stem shared by questions and event names: synonyms folded, suffixes and a final e cut."""
    w = SYNONYMS.get(word, word)
    if w == word:
        for suffix, keep in (("ing", 5), ("ed", 4), ("es", 4), ("s", 3)):
            if w.endswith(suffix) and len(w) > keep and not w.endswith("ss"):
                w = w[: -len(suffix)]
                break
        w = SYNONYMS.get(w, w)
    return w.rstrip("e") if len(w) > 3 else w


def _tokens(text: str) -> list[str]:
    return re.findall(r"[a-z]+|\d+", text.lower())


def _keywords(text: str) -> frozenset[str]:
    return frozenset(_stem(t) for t in _tokens(text) if t not in STOPWORDS)


def _singular(word: str) -> str:
    return word[:-2] if word.endswith(("xes", "shes", "ches")) else word[:-1] if word.endswith("s") and len(word) > 3 else word


def _norm(text: str) -> str:
    t = " " + text.lower().replace("agent-view", "agentview").replace("agent view", "agentview") + " "
    t = t.replace("eye-in-hand", "wrist").replace("eye in hand", "wrist")
    return re.sub(r"\s+", " ", t)


# ----------------------------------------------------------------------------- the episode, from the file


@dataclass
class GroundTruth:
    """One episode's privileged annotations, read straight from its HDF5 file."""

    cameras: list[str]
    objects: list[str]
    steps: list[int]  # control step of each frame
    seen: np.ndarray  # (F, C, O) bool: covers >= min_pixels pixels
    boxes: np.ndarray  # (F, C, O, 4) int
    events: list[tuple[str, int]]  # (name, step) in step order

    @classmethod
    def read(cls, reader, min_pixels: int, numbered_by_place=()) -> GroundTruth:
        boxes = reader.read("object_boxes").astype(int)
        pixels = reader.read("object_pixels")
        gt = cls(cameras=list(reader.cameras), objects=list(reader.object_names),
                 steps=[int(s) for s in reader.read("frame_steps")],
                 seen=(pixels >= min_pixels) & (boxes[..., 0] >= 0), boxes=boxes,
                 events=sorted(((str(e["name"]), int(e["step"])) for e in reader.events), key=lambda e: e[1]))
        for stem in numbered_by_place:
            gt._number_by_place(stem)
        return gt

    def _number_by_place(self, stem: str) -> None:
        """Rename ``stem``'s members as the question files do (their header's ``numbered_by_place``): by
        the left-to-right order of their box where the agent view first sees them, the unseen last."""
        cam = self.cameras.index("agentview") if "agentview" in self.cameras else 0
        pattern = re.compile(rf"^{re.escape(stem)}(\d+)$")
        members = {int(m.group(1)): o for o, n in enumerate(self.objects) if (m := pattern.match(n))}

        def place(index: int):
            o = members[index]
            frames = np.flatnonzero(self.seen[:, cam, o])
            if not frames.size:
                return (True, 0.0, 0.0, index)
            b = self.boxes[frames[0], cam, o]
            return (False, (b[0] + b[2]) / 2, (b[1] + b[3]) / 2, index)

        new_index = dict(zip(sorted(members, key=place), sorted(members)))
        for index, o in members.items():
            self.objects[o] = f"{stem}{new_index[index]}"
        events = []
        for name, step in self.events:
            m = re.match(rf"^(.*{re.escape(stem)})(\d+)$", name)
            if m and int(m.group(2)) in new_index:
                name = f"{m.group(1)}{new_index[int(m.group(2))]}"
            events.append((name, step))
        self.events = events

    @property
    def num_frames(self) -> int:
        return len(self.steps)

    def visible(self, frame: int, cam: int, obj: str) -> bool:
        return bool(self.seen[frame, cam, self.objects.index(obj)])

    def box(self, frame: int, cam: int, obj: str) -> list[int]:
        return [int(v) for v in self.boxes[frame, cam, self.objects.index(obj)]]

    def centre(self, frame: int, cam: int, obj: str) -> tuple[float, float]:
        b = self.box(frame, cam, obj)
        return (b[0] + b[2]) / 2, (b[1] + b[3]) / 2

    def events_by(self, frame: int) -> list[tuple[str, int]]:
        return [e for e in self.events if e[1] <= self.steps[frame]]

    def frame_span(self, step: int) -> tuple[int, int]:
        """[last frame at or before ``step``, first frame at or after it]."""
        before = max((i for i, s in enumerate(self.steps) if s <= step), default=0)
        after = min((i for i, s in enumerate(self.steps) if s >= step), default=self.num_frames - 1)
        return before, after


# ----------------------------------------------------------------------------- words of one task and episode


@dataclass(frozen=True)
class Mention:
    stem: str
    index: int | None
    plural: bool
    objects: tuple[str, ...]  # what it can refer to (one object when specific)
    start: int

    @property
    def specific(self) -> bool:
        """One object (``cover 1``, ``red block``), not a kind (``covers``, ``which cover``)."""
        return len(self.objects) == 1


@dataclass
class Vocabulary:
    """What can be named in one episode: its objects, colours, containers and (possible) task events."""

    profile: TaskProfile
    truth: GroundTruth
    instruction: str = ""
    categories: dict[str, dict[int | None, str]] = field(default_factory=dict, init=False)  # stem -> index -> name
    patterns: list[tuple[re.Pattern, str]] = field(default_factory=list, init=False)  # longest words first
    allowed: set[str] = field(default_factory=set, init=False)  # words the episode's text uses
    events: dict[str, list[frozenset[str]]] = field(default_factory=dict, init=False)  # name -> keyword sets
    clauses: dict[str, str] = field(default_factory=dict, init=False)  # the profile's exact phrase -> event

    def __post_init__(self):
        p, gt = self.profile, self.truth
        for name in gt.objects:
            stem, index = split_index(name)
            self.categories.setdefault(stem, {})[index] = name
        words = {}
        for stem in self.categories:
            words[p.stems.get(stem, stem.replace("_", " "))] = stem
            if stem.isalpha() and stem not in COLOURS and stem not in words.values():
                words.setdefault(stem, stem)
        for w in sorted(words, key=len, reverse=True):
            body = r"[\s-]+".join(map(re.escape, w.split()))
            self.patterns.append((re.compile(rf"\b{body}(e?s)?\b(?:\s*(?:#|no\.)?\s*(\d+)\b)?"), words[w]))
        text = " ".join([p.description, self.instruction, *words, *p.stems, *p.counted,
                         *(ph.words for ph in p.phases), *p.elapsed.values(),
                         *(event_words(e) for e, _ in gt.events)])
        self.allowed = {_singular(t) for t in _tokens(text)} | ALWAYS
        names = {e for e, _ in gt.events}
        for key in p.events:
            names |= {key.format(i=i) for i in range(10)} if "{i}" in key else {key}
        for name in names:
            sets = [_keywords(event_words(name))]
            clause = p.event_question(name)
            sets.append(_keywords(clause))
            self.clauses[clause.lower()] = name
            self.events[name] = sets
        for name, clause in p.elapsed.items():  # "the stove was turned on"
            self.clauses[clause.lower()] = name
            self.events.setdefault(name, []).append(_keywords(clause))

    def mentions(self, text: str) -> list[Mention]:
        """Objects named in ``text`` (normalised), left to right; longest names first."""
        out, t = [], text
        for pattern, stem in self.patterns:
            members = self.categories[stem]
            for m in pattern.finditer(t):
                index = int(m.group(2)) if m.group(2) is not None and None not in members else None
                if index is not None:
                    objs = (members[index],) if index in members else ()
                else:
                    objs = tuple(members[i] for i in sorted(members, key=lambda i: -1 if i is None else i))
                out.append(Mention(stem, index, bool(m.group(1)), objs, m.start()))
            t = pattern.sub(lambda m: " " * len(m.group(0)), t)
        return sorted(out, key=lambda m: m.start)

    def foreign_words(self, text: str) -> list[str]:
        """Colours and object/container nouns in ``text`` that this episode does not have."""
        t = re.sub(r"bounding[\s-]*box(es)?|bbox(es)?|\bbox:", " ", text.lower())
        return sorted({w for w in map(_singular, _tokens(t)) if (w in COLOURS or w in NOUNS) and w not in self.allowed})

    def match_event(self, text: str) -> tuple[str | None, int]:
        """The task event ``text`` refers to (exact profile phrase first, then keywords) and how sure."""
        low = text.lower()
        exact = [(len(c), n) for c, n in self.clauses.items() if c in low]
        if exact:
            return max(exact)[1], 99
        words = _keywords(re.sub(r"\bframes?\s+\d+(\s*(-|to|and)\s*\d+)?", " ", low))
        best: tuple[int, str | None] = (0, None)
        for name, sets in self.events.items():
            for ks in sets:
                if ks and ks <= words and len(ks) > best[0]:
                    best = (len(ks), name)
        return best[1], best[0]


# ----------------------------------------------------------------------------- one pair


@dataclass(frozen=True)
class Verdict:
    verdict: str
    kind: str | None
    reason: str
    truth: str | None = None


def _ints(text: str) -> list[int]:
    return [int(v) for v in re.findall(r"\d+", text)]


def _iou(a, b) -> float:
    ix = max(0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0, min(a[3], b[3]) - max(a[1], b[1]))
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - ix * iy
    return ix * iy / union if union > 0 else 0.0


def _frames_text(v) -> str:
    return f"frame {v[0]}" if v[0] == v[1] else f"frames {v[0]}-{v[1]}"


class Auditor:
    """Classifies pairs of one episode: ``Auditor(truth, profile, instruction).audit(record)``."""

    def __init__(self, truth: GroundTruth, profile: TaskProfile, instruction: str = "") -> None:
        self.gt, self.profile = truth, profile
        self.vocab = Vocabulary(profile, truth, instruction)

    # -- what is asked

    def _cameras(self, q: str) -> list[int]:
        named = []
        if re.search(r"\bwrist\b|gripper camera|hand camera", q) and "wrist" in self.gt.cameras:
            named.append(self.gt.cameras.index("wrist"))
        if re.search(r"\bagentview\b|front camera|third-person|scene camera", q) and "agentview" in self.gt.cameras:
            named.append(self.gt.cameras.index("agentview"))
        return named[:1] or list(range(len(self.gt.cameras)))

    @staticmethod
    def _kind(q: str) -> str | None:
        if re.search(r"\b(closest|nearest)\b", q):
            return "nearest"
        if re.search(r"\b(above|below)\b", q):
            return "above_below"
        if re.search(r"\b(left|right)\b", q):
            return "left_right"
        if re.match(r"\s*(?:(?:by|up to|until) frame \d+, )?did\b", q):  # "by frame 5, did the stove turn on?"
            return "event_by"
        if re.search(r"how many|\bcount\b|number of", q):
            return "count"
        if re.search(r"\bwhere\b|location|bounding box|\bbbox|position|coordinates", q):
            return "location"
        if re.search(r"\bwhen\b|which frames?\b|what frames?\b|how long|at what (frame|step)", q):
            return "frames"
        if re.search(r"event|happened|\bdone\b|progress|so far|accomplish", q):
            return "events_so_far"
        return None

    def _occurrence(self, q: str) -> int | None:
        m = re.search(r"for the (\w+) time", q)
        if m and m.group(1) in ORDINALS:
            return ORDINALS[m.group(1)]
        m = re.search(r"for the (\d+)(?:st|nd|rd|th) time", q)
        return int(m.group(1)) - 1 if m else None

    def _phase(self, q: str):
        """(phase, sureness) the question refers to, by its profile words or keywords."""
        best = (0, None)
        for ph in self.profile.phases:
            if ph.words.lower() in q:
                return ph, 99
            ks = _keywords(ph.words)
            if ks and ks <= _keywords(q) and len(ks) > best[0]:
                best = (len(ks), ph)
        return best[1], best[0]

    # -- the verdict

    def audit(self, rec: VQARecord) -> Verdict:
        q, a = _norm(rec.question), _norm(rec.answer).strip()
        gt, t = self.gt, rec.query_frame
        foreign = self.vocab.foreign_words(q + " " + a)
        if foreign:
            return Verdict("hallucinated", self._kind(q), f"names {', '.join(foreign)}, not in this episode")
        for text, where in ((q, "question"), (a, "answer")):
            bad = [m for m in self.vocab.mentions(text) if not m.objects]
            if bad:
                return Verdict("hallucinated", self._kind(q), f"the {where} names {bad[0].stem} {bad[0].index}, "
                               "which the episode does not have")
        frames = [int(f) for f in re.findall(r"\bframes?\s+(\d+)", q)]
        if any(f >= gt.num_frames for f in frames):
            return Verdict("hallucinated", self._kind(q), f"frame {max(frames)} does not exist "
                           f"({gt.num_frames} frames)")
        kind = self._kind(q)
        is_na = a.strip(" .!").lower() in NA_ANSWERS
        try:
            checked = self._check(kind, q, a, frames[0] if frames else t, t, is_na)
        except _Unanswerable as exc:
            return Verdict("na", exc.kind or kind, f"{'answered N/A; ' if is_na else ''}unanswerable: {exc}")
        except _Hallucinated as exc:
            return Verdict("hallucinated", exc.kind or kind, str(exc))
        kind, truth_text, ok, why = checked
        if is_na:
            return Verdict("na", kind, "answered N/A" + ("" if truth_text == "N/A" else " (there is an answer)"),
                           truth_text)
        if truth_text == "N/A":
            return Verdict("wrong", kind, f"there is no answer ({why}); it answered {rec.answer!r}", truth_text)
        return Verdict("correct" if ok else "wrong", kind, why, truth_text)

    def _check(self, kind, q, a, s, t, is_na):
        """(kind, truth as text or "N/A", answer agrees, why) for a question asked at query frame ``t``."""
        gt = self.gt
        if kind is None:
            raise _Unanswerable("cannot tell what the question asks", None)
        if kind in ("left_right", "above_below", "nearest"):
            return self._relation(kind, q, a, s, is_na)
        if kind == "count":
            return self._count(q, a, s, is_na)
        if kind == "location":
            return self._location(q, a, s, is_na)
        if kind == "frames":
            return self._frames(q, a, t, is_na)
        if kind == "event_by":
            return self._event_by(q, a, s, is_na)
        # events so far, up to frame s
        truth = [e for e, _ in gt.events_by(s)]
        truth_text = ", ".join(event_words(e) for e in truth) or "N/A"
        if is_na:
            return kind, truth_text, False, ""
        stated: list[str] = []
        for part in re.split(r",|;|\band then\b|\bthen\b|\band\b", a):
            part = part.strip(" .")
            if not part:
                continue
            m = re.search(r"\s*(?:x\s*(\d+)|\((\d+)\)|(twice))$", part)
            times = int(m.group(1) or m.group(2) or 2) if m else 1
            name, sure = self.vocab.match_event(part[: m.start()] if m else part)
            if name is None:
                return kind, truth_text, False, f"{part!r} is not a task event"
            if name not in {e for e, _ in gt.events}:
                raise _Hallucinated(f"the answer lists {event_words(name)!r}, which never happened", kind)
            stated += [name] * times
        ok = Counter(stated) == Counter(truth)
        return kind, truth_text, ok, "events as recorded" if ok else "other events than recorded"

    def _objects(self, q: str) -> list[Mention]:
        return self.vocab.mentions(q)

    def _relation(self, kind, q, a, s, is_na):
        gt = self.gt
        cams = self._cameras(q)
        ms = self._objects(q)
        if kind == "nearest":
            group = [m for m in ms if not m.specific]
            anchors = [m for m in ms if m.specific]
            if not group or not anchors:
                raise _Unanswerable("needs a kind of object and one object to measure from", kind)
            anchor, members = anchors[0].objects[0], [o for o in group[0].objects if o != anchors[0].objects[0]]
            answers = set()
            for c in cams:
                if not gt.visible(s, c, anchor):
                    continue
                ax, ay = gt.centre(s, c, anchor)
                dist = sorted((math.hypot(gt.centre(s, c, m)[0] - ax, gt.centre(s, c, m)[1] - ay), m)
                              for m in members if gt.visible(s, c, m))
                answers |= {m for d, m in dist if d - dist[0][0] < NEAREST_TIE}
            truth_text = ", ".join(self.profile.object_words(o) for o in sorted(answers)) or "N/A"
            if is_na or not answers:
                return kind, truth_text, False, "none of them visible with the anchor"
            said = [m for m in self._objects(a) if m.specific]
            ok = len(said) >= 1 and said[0].objects[0] in answers
            return kind, truth_text, ok, "nearest by box centres"
        specific = [m for m in ms if m.specific]
        if len(specific) < 2:
            raise _Unanswerable("needs two objects", kind)
        x, y = specific[0].objects[0], specific[1].objects[0]
        axis, words = (0, ("left", "right")) if kind == "left_right" else (1, ("above", "below"))
        answers = set()
        for c in cams:
            if gt.visible(s, c, x) and gt.visible(s, c, y):
                d = gt.centre(s, c, x)[axis] - gt.centre(s, c, y)[axis]
                answers |= set(words) if abs(d) < RELATION_TIE else {words[d > 0]}
        truth_text = " or ".join(w for w in words if w in answers) or "N/A"
        if is_na or not answers:
            return kind, truth_text, False, "the two are not both visible"
        said = [w for w in words if re.search(rf"\b{w}\b", a)]
        asked = [w for w in words if re.search(rf"\b{w}\b", q)]
        if not said and len(asked) == 1 and re.match(r"\s*(yes|no)\b", a):
            said = [asked[0]] if a.strip().startswith("yes") else [w for w in words if w != asked[0]]
        ok = len(said) == 1 and said[0] in answers
        return kind, truth_text, ok, "by box centres"

    def _count(self, q, a, s, is_na):
        gt, p = self.gt, self.profile
        visual = re.search(r"visible|\bsee\b|\bseen\b|camera|in view", q)
        kind, truth = None, None
        since = re.search(r"how many frames .*\bsince\b|how long (ago|since)", q)
        phase = self._phase(q)[0] if re.search(r"how many frames", q) and not since else None
        if since:
            kind, truth = "elapsed", self._elapsed(q, s)
            if truth is None:
                return kind, "N/A", False, f"not yet by frame {s}"
        elif phase is not None:
            span = self._phase_span(phase, s)
            kind, truth = "phase_length", 0 if span is None else span[1] - span[0] + 1
        elif not visual:
            words = _keywords(q)
            best = (0, None)
            for phrase, names in p.counted.items():
                ks = _keywords(phrase) - {"put"}
                if phrase in q:
                    best = (99, names)
                    break
                if ks <= words and len(ks) > best[0]:
                    best = (len(ks), names)
            names = best[1]
            if names is None and re.search(r"\bevents?\b", q):
                names = tuple({e for e, _ in gt.events})
            if names is None:
                event, sure = self.vocab.match_event(q)
                if event is not None and sure >= 2:
                    if event not in {e for e, _ in gt.events}:
                        raise _Hallucinated(f"asks about {event_words(event)!r}, which never happened", "event_count")
                    names = (event,)
            if names is not None:
                kind, truth = "event_count", sum(e in names for e, _ in gt.events_by(s))
        if kind is None:
            groups = [m for m in self._objects(q) if not m.specific or m.plural]
            if not groups:
                raise _Unanswerable("counts no kind of object or event", "visible_count")
            cams = self._cameras(q)
            kind = "visible_count"
            truth = sum(any(gt.visible(s, c, o) for c in cams) for o in groups[0].objects)
        if is_na:
            return kind, str(truth), False, ""
        a2 = re.sub(r"\bframes?\s+\d+", " ", a)
        nums = _ints(a2) or [NUMBER_WORDS[w] for w in _tokens(a2) if w in NUMBER_WORDS]
        ok = bool(nums) and nums[0] == truth
        return kind, str(truth), ok, "exact count" if ok else ("not a count" if not nums else "another count")

    def _elapsed(self, q, s: int) -> int | None:
        """Frames from the first frame after the named event's first occurrence to frame s (None: not yet)."""
        gt = self.gt
        event, _ = self.vocab.match_event(q)
        if event is None:
            raise _Unanswerable("names no task event to count frames since", "elapsed")
        steps = [st for e, st in gt.events if e == event]
        if not steps:
            raise _Hallucinated(f"asks about {event_words(event)!r}, which never happened", "elapsed")
        if steps[0] > gt.steps[s]:
            return None
        return s - gt.frame_span(steps[0])[1]

    def _location(self, q, a, s, is_na):
        gt = self.gt
        cams = self._cameras(q)
        ms = self._objects(q)
        if not ms:
            raise _Unanswerable("names no object", "box")
        m = ms[0]
        plural = not m.specific
        if plural and not (m.plural or re.search(r"\ball\b", q)):
            raise _Unanswerable(f"which {m.stem}? ({len(m.objects)} of them)", "box")
        a2 = re.sub(r"\bframes?\s+\d+", " ", a)
        floats = re.search(r"\d\.\d", a2)
        nums = _ints(a2)
        stated = [nums[i:i + 4] for i in range(0, len(nums) - len(nums) % 4, 4)]
        if not plural:
            obj = m.objects[0]
            boxes = [gt.box(s, c, obj) for c in cams if gt.visible(s, c, obj)]
            truth_text = " or ".join(str(b) for b in boxes) or "N/A"
            if is_na or not boxes:
                return "box", truth_text, False, f"{obj} not visible in frame {s}"
            ok = not floats and len(nums) == 4 and any(_iou(stated[0], b) >= IOU for b in boxes)
            return "box", truth_text, ok, "IoU >= 0.5" if ok else "box off (IoU < 0.5) or not a box"
        options = []
        for c in cams:
            boxes = [gt.box(s, c, o) for o in m.objects if gt.visible(s, c, o)]
            if boxes:
                options.append(boxes)
        truth_text = " or ".join(", ".join(map(str, bs)) for bs in options) or "N/A"
        if is_na or not options:
            return "boxes", truth_text, False, f"no {m.stem} visible in frame {s}"

        def same(got, want):
            left = list(want)
            for g in got:
                hit = next((w for w in left if _iou(g, w) >= IOU), None)
                if hit is None:
                    return False
                left.remove(hit)
            return not left

        ok = not floats and len(nums) % 4 == 0 and any(same(stated, bs) for bs in options)
        return "boxes", truth_text, ok, "every box IoU >= 0.5" if ok else "boxes off, missing or extra"

    def _event_by(self, q, a, s, is_na):
        """Yes or no: whether the task event the question names had happened by frame s."""
        name, _ = self.vocab.match_event(q)
        if name is None:
            raise _Unanswerable("names no task event", "event_by")
        truth_text = "yes" if any(e == name for e, _ in self.gt.events_by(s)) else "no"
        stated = a.strip(" .!").lower()
        if is_na or stated not in ("yes", "no"):
            return "event_by", truth_text, False, "" if is_na else "not a yes or no"
        ok = stated == truth_text
        return "event_by", truth_text, ok, f"the event log {'agrees' if ok else 'disagrees'} by frame {s}"

    def _frames(self, q, a, t, is_na):
        gt = self.gt
        upto = [int(f) for f in re.findall(r"(?:up to|until|by|before) frame\s+(\d+)", q)]
        t = upto[0] if upto else t
        phase, phase_sure = self._phase(q)
        event, event_sure = self.vocab.match_event(q)
        prefer_phase = phase is not None and (phase_sure > event_sure or (
            phase_sure == event_sure and re.search(r"during|how long|\bwas the\b|\bwere the\b", q)))
        if prefer_phase:
            kind = "phase"
            span = self._phase_span(phase, t)
            truth = None if span is None else [span]
        elif event is not None:
            kind = "event_time"
            steps = [st for e, st in gt.events if e == event]
            if not steps:
                raise _Hallucinated(f"asks about {event_words(event)!r}, which never happened", kind)
            nth = self._occurrence(q)
            if nth is not None:
                if nth >= len(steps):
                    raise _Hallucinated(f"asks about occurrence {nth + 1} of {event_words(event)!r}; "
                                        f"it happened {len(steps)} times", kind)
                steps = steps[nth:nth + 1]
            truth = [list(gt.frame_span(st)) for st in steps if st <= gt.steps[t]] or None
        else:
            raise _Unanswerable("names no task event or phase", "event_time")
        truth_text = " or ".join(_frames_text(v) for v in truth) if truth else "N/A"
        if is_na or truth is None:
            return kind, truth_text, False, f"not yet by frame {t}"
        nums = _ints(a.replace("frames", " ").replace("frame", " "))
        if not nums:
            return kind, truth_text, False, "not a time frame"
        lo, hi = nums[0], (nums[1] if len(nums) > 1 else nums[0])
        ok = any(abs(lo - v[0]) <= FRAME_SLACK and abs(hi - v[1]) <= FRAME_SLACK for v in truth)
        return kind, truth_text, ok, "within a frame at each end" if ok else "other frames"

    def _phase_span(self, phase, t: int) -> list[int] | None:
        """[first, last] frame of `phase` up to frame t; None before it began (or if it lasted no frame)."""
        gt = self.gt
        starts = [st for e, st in gt.events if e == phase.start]
        ends = [st for e, st in gt.events if phase.end and e == phase.end]
        if not starts:
            raise _Hallucinated(f"asks about the time {phase.words!r}, which never happened", "phase")
        if starts[0] > gt.steps[t]:
            return None
        first = min(i for i, st in enumerate(gt.steps) if st >= starts[0])
        last = t if not ends or ends[0] > gt.steps[t] else max(
            (i for i, st in enumerate(gt.steps) if st < ends[0]), default=-1)
        return [first, last] if first <= last else None


class _Unanswerable(Exception):
    def __init__(self, why: str, kind: str | None) -> None:
        super().__init__(why)
        self.kind = kind


class _Hallucinated(Exception):
    def __init__(self, why: str, kind: str | None) -> None:
        super().__init__(why)
        self.kind = kind


# ----------------------------------------------------------------------------- a whole file


def _shares(verdicts: list[str]) -> dict[str, Any]:
    n = len(verdicts)
    c = Counter(verdicts)
    return {"pairs": n, **{v: c.get(v, 0) for v in VERDICTS},
            "shares": {v: round(c.get(v, 0) / n, 4) if n else 0.0 for v in VERDICTS}}


def _table(rows: list[tuple[str, list[str]]]) -> dict[str, Any]:
    families = [f for f in (*FAMILIES, "other") if any(fam == f for fam, _ in rows)]
    return {"overall": _shares([v for _, v in rows]),
            "per_family": {f: _shares([v for fam, v in rows if fam == f]) for f in families}}


def audit_file(file: str | Path, data: str | Path, kept_only: bool = False) -> dict[str, Any]:
    """Audit every pair of ``file`` (made from dataset ``data``); returns the report (see :func:`write_audit`)."""
    vqa = load_vqa(file, data, kept_only=kept_only)
    header = vqa.header
    min_pixels = int(header.get("describer", {}).get("min_pixels", DEFAULT_MIN_PIXELS))
    store = DatasetStore(data)
    profile = profile_for(header["task"])
    auditors: dict[int, Auditor] = {}
    details = []
    for rec in vqa.records:
        if rec.episode not in auditors:
            with store.open_episode(rec.episode) as ep:
                truth = GroundTruth.read(ep, min_pixels, header.get("numbered_by_place", ()))
                auditors[rec.episode] = Auditor(truth, profile, ep.instruction)
        v = auditors[rec.episode].audit(rec)
        family = KIND_FAMILY.get(v.kind or "", {"count": "counting", "location": "location",
                                                "frames": "time_frame"}.get(v.kind or "", None))
        family = family or (rec.family if rec.family in FAMILIES else "other")
        future = bool(re.findall(r"\bframes?\s+(\d+)", rec.question)) and max(
            int(f) for f in re.findall(r"\bframes?\s+(\d+)", rec.question)) > rec.query_frame
        details.append({"episode": rec.episode, "query_frame": rec.query_frame, "family": family, "kind": v.kind,
                        "declared_family": rec.family, "question": rec.question, "answer": rec.answer,
                        "kept": rec.kept, "verdict": v.verdict, "reason": v.reason, "truth": v.truth,
                        "asks_future_frame": future})
    llm = header.get("llm") or {}
    report = {
        "kind": "halo-vqa-audit", "format_version": 1, "file": str(Path(file)), "data": str(Path(data)),
        "task": header["task"], "backend": header["backend"],
        "pipeline": llm.get("pipeline", "stagewise") if header["backend"] == "openai" else "offline",
        "model": llm.get("model"), "episodes": len({d["episode"] for d in details}),
        "all": _table([(d["family"], d["verdict"]) for d in details]),
        "kept": _table([(d["family"], d["verdict"]) for d in details if d["kept"]]),
        "asks_future_frame": sum(d["asks_future_frame"] for d in details),
        "pairs": details,
    }
    return report


def label(report: dict[str, Any]) -> str:
    who = report["backend"] if report["backend"] == "offline" else f"{report['pipeline']} ({report['model']})"
    return f"{report['task']}, {who}"


def format_audit(report: dict[str, Any], subset: str = "all") -> str:
    table = report[subset]
    head = ("family", "pairs", *(VERDICT_WORDS[v] for v in VERDICTS))
    rows = [(f, str(c["pairs"]), *(f"{c['shares'][v]:.1%}" for v in VERDICTS))
            for f, c in [*table["per_family"].items(), ("all", table["overall"])]]
    widths = [max(len(x) for x in col) for col in zip(head, *rows)]
    lines = [f"audit of {label(report)}: {table['overall']['pairs']} {'kept ' if subset == 'kept' else ''}pairs, "
             f"{report['episodes']} episodes"]
    lines += ["  ".join(f"{c:<{w}}" for c, w in zip(r, widths)).rstrip() for r in (head, *rows)]
    lines.insert(2, "-" * len(lines[1]))
    return "\n".join(lines)


def plot_audit(report: dict[str, Any], path: str | Path, subset: str = "all") -> Path:
    """Stacked bars per family of the correct / wrong / hallucinated / N/A shares, as a PNG."""
    from halo_policy.plotting import pyplot, save_figure

    plt = pyplot()

    table = report[subset]
    names = [*table["per_family"], "all"]
    counts = [*table["per_family"].values(), table["overall"]]
    colours = {"correct": "#2e8b57", "wrong": "#c0392b", "hallucinated": "#e67e22", "na": "#95a5a6"}
    fig, ax = plt.subplots(figsize=(7, 0.5 * len(names) + 1.6))
    left = np.zeros(len(names))
    for v in VERDICTS:
        share = np.array([c["shares"][v] for c in counts])
        ax.barh(names, share, left=left, color=colours[v], label=VERDICT_WORDS[v])
        left += share
    ax.set_yticks(range(len(names)), [f"{n} ({c['pairs']})" for n, c in zip(names, counts)])
    ax.invert_yaxis()
    ax.set_xlim(0, 1)
    ax.set_xlabel("share of pairs")
    ax.set_title(f"VQA audit: {label(report)}", fontsize=10)
    ax.legend(ncol=4, loc="upper center", bbox_to_anchor=(0.5, -0.25 if len(names) < 4 else -0.12),
              frameon=False, fontsize=8)
    return save_figure(fig, path, dpi=120)


def audit_paths(file: str | Path) -> tuple[Path, Path]:
    """Default outputs beside the question file: ``<stem>.audit.json`` and ``<stem>.audit.png``."""
    file = Path(file)
    stem = file.name.removesuffix(".gz").removesuffix(".jsonl")
    return file.with_name(stem + ".audit.json"), file.with_name(stem + ".audit.png")


def write_audit(report: dict[str, Any], json_path: str | Path, png_path: str | Path | None) -> None:
    write_json(json_path, report)
    if png_path is not None:
        plot_audit(report, png_path)
