"""VQA pairs for co-training: a question file (`halo vqa`) attached to the loaded episodes.

Each kept pair becomes a `VQAPick` (frame index, question ids, answer indices, the steps of the
frames the question names) on its episode's `EpisodeArrays.vqa`; `make_batch(..., questions=V)`
then draws V of them per episode next to the action queries. The answer vocabulary is built from
every answer in the file.
"""

from __future__ import annotations

import re
from typing import NamedTuple

import numpy as np

from halo_policy.models.batch_keys import FRAME_REFERENCE_SLOTS
from halo_policy.models.text import encode_text
from halo_policy.models.text_head import AnswerVocabulary, copied_boxes


# how a question names a recorded frame: "in frame 7", "by frame 13", "frames 3-9"
FRAME_REFERENCE = re.compile(r"\bframes?\s+(\d+)(?:\s*-\s*(\d+))?", re.IGNORECASE)


class VQAPick(NamedTuple):
    frame: int  # the query frame, where the question is asked
    question: np.ndarray  # its Qwen3 ids
    answer: np.ndarray  # compact answer-vocabulary indices ending in EOS
    frame_refs: np.ndarray  # (FRAME_REFERENCE_SLOTS,) control steps of the frames it names, -1: none
    copy_boxes: np.ndarray = np.zeros((0, 4), np.float32)  # (n, 4) the answer's boxes, one per copy token
    relation_boxes: np.ndarray = np.zeros((0, 4), np.float32)  # (2 * C, 4) a relation's objects' true boxes


def frame_reference_steps(question: str, frame_steps) -> np.ndarray:
    """The control steps of the first frames `question` names, -1 in the slots it leaves empty (and
    for a frame number the episode does not have). Frame numbers index the recorded frames; the
    policy reads them at the time code of that step (PolicyConfig.frame_refs), the code its memory
    entries carry, since a tokenised "13" is two digits the pooled question can hardly tell from "31"."""
    frames = [int(g) for m in FRAME_REFERENCE.finditer(question) for g in m.groups() if g is not None]
    out = np.full(FRAME_REFERENCE_SLOTS, -1, np.int64)
    for slot, f in enumerate(frames[:FRAME_REFERENCE_SLOTS]):
        if 0 <= f < len(frame_steps):
            out[slot] = frame_steps[f]
    return out


def vqa_pick(episode, frame: int, question_ids, answer_ids, question: str, copy_boxes=None,
             relation_boxes=None) -> VQAPick:
    """One pair as training and `halo eval-vqa` ask it, with the steps of the frames it names."""
    return VQAPick(frame, np.asarray(question_ids, np.int64), np.asarray(answer_ids, np.int64),
                   frame_reference_steps(question, episode.frame_steps),
                   np.asarray([] if copy_boxes is None else copy_boxes, np.float32).reshape(-1, 4),
                   np.asarray([] if relation_boxes is None else relation_boxes, np.float32).reshape(-1, 4))


def relation_boxes(record, desc) -> list[list[int]] | None:
    """The true boxes of the two objects a left/right or above/below pair compares, in the order its
    question names them, in each of the episode's cameras at the frame it names (from the offline
    backend's `spec` and the episode's annotations, numbered by place as the questions were): two
    times C boxes, object after object, [0, 0, 0, 0] where a camera did not see the object. None for
    any other pair, one without a spec, or one whose own camera missed either object."""
    spec = record.spec or {}
    if spec.get("kind") not in ("left_right", "above_below") or record.answer == "N/A":
        return None
    frame, camera, names = spec.get("frame"), spec.get("camera"), spec.get("objects", [])
    if (len(names) != 2 or camera not in desc.cameras or not isinstance(frame, int)
            or not 0 <= frame < desc.num_frames or not all(n in desc.object_names for n in names)
            or not all(desc.is_visible(frame, camera, n) for n in names)):
        return None
    return [desc.box(frame, cam, n) if desc.is_visible(frame, cam, n) else [0, 0, 0, 0]
            for n in names for cam in desc.cameras]


def attach_vqa(vqa_file, data_dir, episodes, train_episodes, max_text_tokens: int,
               copy: bool = False, relation: bool = False) -> tuple[AnswerVocabulary, int]:
    """Fill `episodes[i].vqa` from the question file. Returns the answer vocabulary (with `copy`, its
    boxes are copy tokens: PolicyConfig.box_copy) and the decoder length that holds the longest
    answer plus its end token (the text head is sized by the file). With `relation`, each relation
    pair carries its two objects' true boxes (PolicyConfig.box_relation).
    Raises a ValueError (naming the file) for a file made from another dataset, one with no pair
    for any training episode, or a pair whose frame is outside its episode."""
    from halo_policy.vqa.io import load_vqa

    data = load_vqa(vqa_file, data_dir)
    vocab = AnswerVocabulary.from_answers({r.answer for r in data.records}, copy)
    answers = {a: vocab.encode(a, 10_000) for a in {r.answer for r in data.records}}
    answer_tokens = max(len(ids) for ids in answers.values())
    by_episode = data.by_episode()
    questions: dict[str, np.ndarray] = {}
    descs = _numbered_descriptions(data_dir, episodes, data.header) if relation else {}
    for e in episodes:
        e.vqa = []
        for r in by_episode.get(e.index, []):
            if not 0 <= r.query_frame < len(e.frame_steps):
                raise ValueError(f"{vqa_file}: episode {e.index} has {len(e.frame_steps)} frames, a pair asks at "
                                 f"frame {r.query_frame}")
            if r.question not in questions:
                questions[r.question] = np.asarray(encode_text(r.question, max_text_tokens) or [0], np.int64)
            boxes = copied_boxes(r.answer) if copy else None
            pair = relation_boxes(r, descs[e.index]) if relation else None
            e.vqa.append(vqa_pick(e, r.query_frame, questions[r.question], answers[r.answer], r.question, boxes, pair))
    if not any(e.vqa for e in train_episodes):
        raise ValueError(f"{vqa_file}: no kept question for any training episode of {data_dir}")
    return vocab, answer_tokens


def _numbered_descriptions(data_dir, episodes, header: dict) -> dict:
    """The episodes' annotation descriptions with look-alikes numbered by place as the question file's
    were (its header names the stems), by episode index."""
    from halo_policy.train.box_reading import episode_descriptions
    from halo_policy.vqa.describe import number_by_place

    stems = tuple(header.get("numbered_by_place", ()))
    indices = [e.index for e in episodes]
    return {i: number_by_place(d, stems) for i, d in zip(indices, episode_descriptions(data_dir, indices))}
