"""What the VQA pipeline knows about each task: a description, words for objects and events, relevance.

This is the text a person would give a VLM with the task (the paper's "task description"), plus what
the offline judge needs to score task alignment: which objects are distractors, which events are
worth counting, and which intervals between two events are worth remembering. A task without a
profile gets :data:`GENERIC`: every object relevant, event names turned into words.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from halo_policy.answers import split_index


@dataclass(frozen=True)
class Phase:
    """An interval between two events, e.g. the stove being on; ``end`` None: it lasts to the end."""

    start: str
    end: str | None
    words: str  # fits "During which frames {words}?", e.g. "was the stove on"

    @property
    def events(self) -> tuple[str, ...]:
        """(start,) or (start, end): the events a phase question names."""
        return (self.start,) + ((self.end,) if self.end else ())


@dataclass(frozen=True)
class TaskProfile:
    description: str
    stems: dict[str, str] = field(default_factory=dict)  # object-name stem -> words ("cube" -> "block")
    distractors: tuple[str, ...] = ()  # stems of objects irrelevant to the task
    events: dict[str, str] = field(default_factory=dict)  # event name (digits as {i}) -> "When did {...}?"
    counted: dict[str, tuple[str, ...]] = field(default_factory=dict)  # "{...} by frame s" -> event names
    phases: tuple[Phase, ...] = ()
    # events whose age matters: name -> clause for "how many frames had passed since {...}"
    elapsed: dict[str, str] = field(default_factory=dict)
    # stems of look-alike objects at places drawn per episode: their index would name nothing a camera
    # shows, so each episode renumbers them left to right as the agent view first sees them
    # (describe.number_by_place); "plate 0" is then the leftmost plate
    numbered_by_place: tuple[str, ...] = ()
    # offline backend: query frames drawn per episode by default, so that 50 quick-preset
    # demonstrations give the paper's 20k-30k kept pairs (measured; docs/experiments/2026-12-vqa-kept-pairs-v0.md)
    offline_draws: int = 2000

    # -- objects

    def object_words(self, name: str) -> str:
        """``cover1`` -> "cover 1", ``cube0`` -> "block 0", ``target`` -> "red block" (per profile)."""
        stem, index = split_index(name)
        words = self.stems.get(stem, stem.replace("_", " "))
        return words if index is None else f"{words} {index}"

    def category(self, name: str) -> str:
        return split_index(name)[0]

    def category_words(self, stem: str) -> str:
        return self.stems.get(stem, stem.replace("_", " ")) + "s"

    def relevant(self, name: str) -> bool:
        return self.category(name) not in self.distractors

    # -- events

    def event_question(self, name: str) -> str:
        """The clause after "When did", e.g. "the robot lift cover 1"; a humanised name as fallback."""
        stem, index = split_index(name)
        if name in self.events:
            return self.events[name]
        if index is not None and stem + "{i}" in self.events:
            return self.events[stem + "{i}"].format(i=index)
        return event_words(name)


def event_words(name: str) -> str:
    """The concise form used in answers: ``lifted_cover1`` -> "lifted cover 1"."""
    stem, index = split_index(name)
    words = stem.strip("_").replace("_", " ")
    return words if index is None else f"{words} {index}"


GENERIC = TaskProfile(description="A robot manipulates objects on a table in front of an agent-view camera; "
                                  "a second camera sits on its wrist.")

PROFILES: dict[str, TaskProfile] = {
    "RetrieveObject-v1": TaskProfile(
        offline_draws=3000,  # its time frames and most cover boxes are the same in every episode
        description=("A red block is shown on the table while covers hover above the possible places; the "
                     "covers then come down and hide it. After a delay the robot must lift the cover that "
                     "hides the red block and carry the block to the green mat. Lifting the wrong cover "
                     "fails the task, so the robot must remember where the red block was. Other coloured "
                     "blocks are distractors."),
        stems={"target": "red block", "distractor": "distractor block"},
        distractors=("distractor",),
        events={"covers_lowered": "the covers come down over the red block",
                "lifted_cover{i}": "the robot lift cover {i}",
                "target_cover_lifted": "the robot lift the cover over the red block"},
        # hidden from the covers' coming down until the cover over it is lifted (to the end if never)
        phases=(Phase("covers_lowered", "target_cover_lifted", "was the red block hidden under a cover"),),
    ),
    "ReturnToContainer-v1": TaskProfile(
        offline_draws=1500,
        description=("A block rests on one of three coloured plates. The robot picks it up, puts it in the "
                     "sink, waits, then must put it back on the plate it came from. Once the block has "
                     "left, nothing in view shows which plate that was, so the robot must remember it. The plates are "
                     "numbered from left to right as the agent-view camera sees them."),
        numbered_by_place=("plate",),
        events={"picked_from_plate": "the robot pick the block up from its plate",
                "placed_in_sink": "the robot put the block in the sink",
                "picked_from_sink": "the robot take the block out of the sink",
                "placed_on_plate{i}": "the robot put the block on plate {i}"},
        phases=(Phase("picked_from_plate", "placed_in_sink", "was the robot carrying the block to the sink"),
                Phase("placed_in_sink", "picked_from_sink", "was the block in the sink")),
    ),
    "StoreNObjects-v1": TaskProfile(
        offline_draws=900,
        description=("Blocks stand on the table beside a bin: a hole in the table over a chute that slides "
                     "what is dropped in under the table, out of sight. The robot must put exactly N blocks "
                     "(N is in the instruction) into the bin, then press the button. It cannot see how many "
                     "are already inside, so it must count them. The blocks are "
                     "numbered from left to right as the agent-view camera first sees them."),
        stems={"cube": "block"},
        numbered_by_place=("cube",),
        events={"stored_block": "the robot put a block in the bin",
                "button_pressed": "the robot press the button"},
        counted={"blocks had been put in the bin": ("stored_block",)},
    ),
    "HeatStove-v1": TaskProfile(
        offline_draws=2200,  # short episodes: most draws repeat a question, more are needed for 20k
        description=("The robot presses the yellow button to turn the stove on, lets it heat for T minutes (T "
                     "is in the instruction) and presses the blue button to turn it off. The burner does not "
                     "show how long it has been on, so the robot must remember when it turned it on."),
        events={"stove_on": "the stove turn on", "stove_off": "the stove turn off"},
        counted={"times had the robot turned the stove on or off": ("stove_on", "stove_off")},
        phases=(Phase("stove_on", "stove_off", "was the stove on"),),
        elapsed={"stove_on": "the stove was turned on"},  # the timer the task is about
    ),
    "CollabStore-v1": TaskProfile(
        offline_draws=1100,
        description=("A partner gripper makes three trips to a bin that hides what falls in (a hole in the "
                     "table over a chute); on one to three of them it carries a purple block and drops it "
                     "in, on the others its fingers are empty. Then it leaves. The "
                     "robot must add purple blocks from its own pile until the bin holds the total in the "
                     "instruction, then add the green block. It must remember how many the partner stored. Blocks of one kind are "
                     "numbered from left to right as the agent-view camera first sees them."),
        stems={"pblock": "partner block", "rblock": "purple block", "green": "green block"},
        numbered_by_place=("pblock", "rblock"),
        events={"partner_stored_block": "the partner put a purple block in the bin",
                "partner_gone": "the partner leave",
                "robot_stored_block": "the robot put a purple block in the bin",
                "green_stored": "the robot put the green block in the bin"},
        counted={"purple blocks had the partner put in the bin": ("partner_stored_block",),
                 "purple blocks were in the bin": ("partner_stored_block", "robot_stored_block")},
    ),
}


def profile_for(task: str) -> TaskProfile:
    return PROFILES.get(task, GENERIC)
