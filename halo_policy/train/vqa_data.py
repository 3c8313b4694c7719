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
from halo_policy.models.text_head import AnswerVocabulary


# how a question names a recorded frame: "in frame 7", "by frame 13", "frames 3-9"
FRAME_REFERENCE = re.compile(r"\bframes?\s+(\d+)(?:\s*-\s*(\d+))?", re.IGNORECASE)


class VQAPick(NamedTuple):
    frame: int  # the query frame, where the question is asked
    question: np.ndarray  # its Qwen3 ids
    answer: np.ndarray  # compact answer-vocabulary indices ending in EOS
    frame_refs: np.ndarray  # (FRAME_REFERENCE_SLOTS,) control steps of the frames it names, -1: none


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


def vqa_pick(episode, frame: int, question_ids, answer_ids, question: str) -> VQAPick:
    """One pair as training and `halo eval-vqa` ask it, with the steps of the frames it names."""
    return VQAPick(frame, np.asarray(question_ids, np.int64), np.asarray(answer_ids, np.int64),
                   frame_reference_steps(question, episode.frame_steps))


def attach_vqa(vqa_file, data_dir, episodes, train_episodes, max_text_tokens: int) -> tuple[AnswerVocabulary, int]:
    """Fill `episodes[i].vqa` from the question file. Returns the answer vocabulary and the decoder
    length that holds the longest answer plus its end token, both from the training episodes' answers.
    Raises a ValueError (naming the file) for a file made from another dataset, one with no pair
    for any training episode, or a pair whose frame is outside its episode."""
    from halo_policy.vqa.io import load_vqa

    data = load_vqa(vqa_file, data_dir)
    # the vocabulary and the decoder length from the training episodes' answers alone: a validation
    # answer must not shape what the head can say (`halo eval-vqa` scores held-out answers as text)
    train_ids = {e.index for e in train_episodes}
    trained = {r.answer for r in data.records if r.episode in train_ids}
    if not trained:
        raise ValueError(f"{vqa_file}: no kept question for any training episode of {data_dir}")
    vocab = AnswerVocabulary.from_answers(trained)
    answers = {a: vocab.encode(a, 10_000) for a in trained}
    answer_tokens = max(len(ids) for ids in answers.values())
    by_episode = data.by_episode()
    questions: dict[str, np.ndarray] = {}
    for e in episodes:
        e.vqa = []
        for r in by_episode.get(e.index, []):
            if not 0 <= r.query_frame < len(e.frame_steps):
                raise ValueError(f"{vqa_file}: episode {e.index} has {len(e.frame_steps)} frames, a pair asks at "
                                 f"frame {r.query_frame}")
            if r.answer not in answers:  # a validation episode's answer: it is never trained on
                continue
            if r.question not in questions:
                questions[r.question] = np.asarray(encode_text(r.question, max_text_tokens) or [0], np.int64)
            e.vqa.append(vqa_pick(e, r.query_frame, questions[r.question], answers[r.answer], r.question))
    if not any(e.vqa for e in train_episodes):
        raise ValueError(f"{vqa_file}: no kept question for any training episode of {data_dir}")
    return vocab, answer_tokens
