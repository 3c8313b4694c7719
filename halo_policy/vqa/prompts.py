"""Prompts for an LLM backend, written for this project after the structure of the paper's two prompts.

Generation: task instruction and description, the event summary with frame numbers, per-frame and
per-camera object boxes, a list of QUERY-FRAME INDEXES, one memory question and concise answer per
index, a JSON reply. Judging: the same episode context plus a bundle of candidates with integer ids,
scores 1-5 and keep/skip, a JSON reply. Only frames up to the last query frame of a request are shown:
questions are about the past. The single-prompt baseline: the whole raw trajectory (proprioception,
actions, object positions and boxes per frame, no event summary), optionally the frames as images, and
every query frame of the episode in one request, answered in the generation schema.
"""

from __future__ import annotations

import json

from halo_policy.answers import format_box
from halo_policy.vqa.describe import EpisodeDescription
from halo_policy.vqa.tasks import TaskProfile

GENERATION_SYSTEM = """\
You write memory questions that train a robot policy. You are given a task instruction, a description \
of the task, a summary of the task events labelled by frame number, and, for each frame and camera, the \
visible objects with their bounding boxes [x_min, y_min, x_max, y_max] in image pixels. You are also \
given a list of QUERY-FRAME INDEXES.

For each QUERY-FRAME INDEX, in the order given:
1. Work out, from the event summary and the per-frame information, what has happened in the episode up \
to that frame.
2. Write ONE question the robot could answer at that frame only by remembering earlier observations \
(up to and including the query frame, never later ones). Pick what the task needs most:
   - counting: how many objects of a kind a camera saw in a frame, how many times an event had happened, for how many frames a state (the stove on) had lasted, or how many frames had passed since an event
   - location: the bounding box of an object in a given frame and camera
   - task events: which task events had happened up to a frame, or whether one had
   - time frame: between which frames an event happened
   - relation: where one object was relative to another (left of, right of, nearest to)
   Rules: ask only what helps to solve the task; refer to frames by number ("frame 12"), never "the \
first frame" or "the last frame"; name the camera when the answer depends on it.
3. Answer from the given information only, in as few words as possible: a number ("2"), a box \
("[12, 30, 18, 36]"; several boxes separated by commas), a short list of events ("covers lowered, \
lifted cover 1"), a time frame ("frames 10-20") or a word ("left", "yes"). If nothing task-relevant can be \
asked or answered at that frame, answer "N/A".

Examples:
- QUERY-FRAME INDEX 19: "In the wrist camera, how many blocks were visible in frame 19?" -> "2"
- QUERY-FRAME INDEX 12: "What was the location of the red block in frame 12 in the agent-view camera?" \
-> "[30, 22, 36, 28]"
- QUERY-FRAME INDEX 38: "Which task events had happened up to frame 38?" -> "picked block, placed in sink"
- QUERY-FRAME INDEX 20: "By frame 9, did the stove turn on yet?" -> "yes"
- QUERY-FRAME INDEX 13: "When did the robot lower the covers?" -> "frames 10-11"

Reply with one JSON object and nothing else:
{"results": [{"description-of-query": "<counting | location | task events | time frame | relation>, \
<camera or none>", "query": "<the question>", "answer": "<the concise answer>"}, ...]}
with exactly one entry per QUERY-FRAME INDEX, in the order of the list."""

JUDGE_SYSTEM = """\
You check candidate question-answer pairs generated for one robot episode. You are given the same \
episode context as the question writer (task instruction, task description, event summary with frame \
numbers, per-frame and per-camera visible objects with bounding boxes), then a BUNDLE of candidates, \
each with an integer "id", the "query_frame" at which the robot is asked, a "query" and an "answer".

For each candidate judge:
1. Task alignment: do the question and answer help to solve the task in the instruction?
2. Grounding: is the answer correct and specific for the frames and camera the question refers to?
3. Memory dependence: does answering at the query frame REQUIRE recalling earlier observations or events?

Scores (integers 1-5):
5 = helps the task, correct, needs memory
4 = helps the task, correct, partly needs memory
3 = helps the task, correct, needs memory only a little
2 = correct but not useful (about a distractor, or answerable from the query frame alone), or "N/A"
1 = wrong, or irrelevant to the task
Decision: "keep" if the score is 3 or more, else "skip".

Reply with one JSON object and nothing else, one entry for every id, none skipped:
{"results": [{"id": <integer>, "score": <integer>, "decision": "keep" | "skip"}, ...]}"""


def episode_context(desc: EpisodeDescription, profile: TaskProfile, last_frame: int,
                    context_frames: int | None = None) -> str:
    """The shared user-message part: instruction, description, events and frames up to ``last_frame``."""
    first = 0 if context_frames is None else max(0, last_frame - context_frames + 1)
    step = int(desc.frame_steps[last_frame])
    shown = EpisodeDescription(
        episode=desc.episode, task=desc.task, instruction=desc.instruction, cameras=desc.cameras,
        object_names=desc.object_names, frame_steps=desc.frame_steps[: last_frame + 1],
        boxes=desc.boxes[: last_frame + 1], visible=desc.visible[: last_frame + 1],
        events=[e for e in desc.events if e.step <= step],
    )
    frames = shown.frame_lines(profile).splitlines()[first:]
    note = f" (frames {first}-{last_frame})" if first else ""
    return (f"TASK INSTRUCTION: {desc.instruction}\n\n"
            f"TASK DESCRIPTION: {profile.description}\n\n"
            f"SUMMARY OF TASK EVENTS:\n{shown.event_summary()}\n\n"
            f"PER-FRAME INFORMATION{note} (frame, control step, then per camera the visible objects and "
            f"their boxes):\n" + "\n".join(frames))


def generation_messages(desc: EpisodeDescription, profile: TaskProfile, query_frames: list[int],
                        context_frames: int | None = None) -> list[dict]:
    context = episode_context(desc, profile, max(query_frames), context_frames)
    return [{"role": "system", "content": GENERATION_SYSTEM},
            {"role": "user", "content": f"{context}\n\nQUERY-FRAME INDEXES: {json.dumps(query_frames)}"}]


def judge_messages(desc: EpisodeDescription, profile: TaskProfile, items: list[dict],
                   context_frames: int | None = None) -> list[dict]:
    context = episode_context(desc, profile, max(i["query_frame"] for i in items), context_frames)
    return [{"role": "system", "content": JUDGE_SYSTEM},
            {"role": "user", "content": f"{context}\n\nBUNDLE:\n{json.dumps(items, indent=1)}"}]


def generation_schema(n: int) -> dict:
    item = {"type": "object", "additionalProperties": False,
            "properties": {"description-of-query": {"type": "string"}, "query": {"type": "string"},
                           "answer": {"type": "string"}},
            "required": ["description-of-query", "query", "answer"]}
    return _results_schema(item, n)


def judge_schema(n: int) -> dict:
    item = {"type": "object", "additionalProperties": False,
            "properties": {"id": {"type": "integer"}, "score": {"type": "integer", "enum": [1, 2, 3, 4, 5]},
                           "decision": {"type": "string", "enum": ["keep", "skip"]}},
            "required": ["id", "score", "decision"]}
    return _results_schema(item, n)


def _results_schema(item: dict, n: int) -> dict:
    return {"type": "object", "additionalProperties": False, "required": ["results"],
            "properties": {"results": {"type": "array", "items": item, "minItems": n, "maxItems": n}}}


# ----------------------------------------------------------------------------- the single-prompt baseline

SINGLE_PROMPT_SYSTEM = """\
You write memory questions that train a robot policy. You are given a task instruction, a description \
of the task, and the whole raw trajectory of one episode: for every recorded frame its control step, \
the robot's proprioception (hand position x, y, z in cm, finger gap in mm, gripper command: -1 open, \
1 closed), the mean action it executed until the next frame (hand displacement x, y, z and gripper, in \
hundredths of the [-1, 1] range), the world position (x, y, z in cm) of every annotated object, and, \
per camera, the visible objects with their bounding boxes [x_min, y_min, x_max, y_max] in image pixels.{images} No summary of the task events is given: work \
them out from the trajectory yourself. You are also given a list of QUERY-FRAME INDEXES.

For each QUERY-FRAME INDEX, in the order given:
1. Work out what has happened in the episode up to that frame.
2. Write ONE question the robot could answer at that frame only by remembering earlier observations \
(up to and including the query frame, never later ones): how many objects of a kind a camera saw, the \
bounding box of an object in a frame and camera, which task events had happened, between which frames \
an event happened, or where one object was relative to another. Ask only what helps to solve the task; \
refer to frames by number ("frame 12"); name the camera when the answer depends on it.
3. Answer from the given information only, in as few words as possible: a number ("2"), a box \
("[12, 30, 18, 36]"), a short list of events ("covers lowered, lifted cover 1"), a time frame \
("frames 10-20") or a word ("left"). If nothing task-relevant can be asked or answered, answer "N/A".

Reply with one JSON object and nothing else:
{{"results": [{{"description-of-query": "<counting | location | task events | time frame | relation>, \
<camera or none>", "query": "<the question>", "answer": "<the concise answer>"}}, ...]}}
with exactly one entry per QUERY-FRAME INDEX, in the order of the list."""

IMAGES_NOTE = (" After the text come the camera images of every frame, each labelled with its frame number "
               "and camera.")


def _ints(values, scale: float) -> str:
    return ", ".join(str(int(round(float(v) * scale)) or 0) for v in values)


def raw_trajectory(desc: EpisodeDescription, profile: TaskProfile, proprio, actions, positions) -> str:
    """One compact line per frame: step, proprio, mean action to the next frame, object positions, boxes
(integers: centimetres, millimetres for the finger gap, hundredths for actions; velocities left out).

    ``proprio`` (T, 8), ``actions`` (T, 4) and ``positions`` (T, O, 3) are the episode's per-step arrays.
    """
    names = [profile.object_words(n) for n in desc.object_names]
    T = len(actions)
    lines = []
    for f in range(desc.num_frames):
        step = int(desc.frame_steps[f])
        end = int(desc.frame_steps[f + 1]) if f + 1 < desc.num_frames else T
        p = proprio[min(step, T - 1)]
        act = actions[min(step, T - 1): max(end, step + 1)].mean(axis=0)
        parts = [f"frame {f} (step {step})",
                 f"hand ({_ints(p[:3], 100)}) gap {_ints(p[6:7], 1000)} grip {_ints(p[7:8], 1)}",
                 f"action [{_ints(act, 100)}]",
                 "objects " + ", ".join(f"{n} ({_ints(positions[min(step, T - 1), o], 100)})"
                                        for o, n in enumerate(names))]
        for c, cam in enumerate(desc.cameras):
            seen = [f"{names[o]} {format_box(desc.boxes[f, c, o])}" for o in range(len(names)) if desc.visible[f, c, o]]
            parts.append(f"{cam}: {', '.join(seen) if seen else 'none'}")
        lines.append(" | ".join(parts))
    return "\n".join(lines)


def single_prompt_messages(desc: EpisodeDescription, profile: TaskProfile, trajectory: str,
                           query_frames: list[int], images: list[tuple[int, str, str]] | None = None) -> list[dict]:
    """The whole raw trajectory and every query frame of one episode in one request.

    ``images``: (frame, camera, data URL) to attach as image parts (for endpoints that take images).
    """
    text = (f"TASK INSTRUCTION: {desc.instruction}\n\n"
            f"TASK DESCRIPTION: {profile.description}\n\n"
            f"RAW TRAJECTORY (frame, control step, proprioception, action, object positions, then per camera "
            f"the visible objects and their boxes):\n{trajectory}\n\n"
            f"QUERY-FRAME INDEXES: {json.dumps(query_frames)}")
    system = SINGLE_PROMPT_SYSTEM.format(images=IMAGES_NOTE if images else "")
    if not images:
        return [{"role": "system", "content": system}, {"role": "user", "content": text}]
    parts: list[dict] = [{"type": "text", "text": text}]
    for frame, camera, url in images:
        parts += [{"type": "text", "text": f"frame {frame}, {camera} camera:"},
                  {"type": "image_url", "image_url": {"url": url}}]
    return [{"role": "system", "content": system}, {"role": "user", "content": parts}]
