"""VQA pairs for co-training: a question file (`halo vqa`) attached to the loaded episodes.

Each kept pair becomes (frame index, question ids, answer indices) on its episode's
`EpisodeArrays.vqa`; `make_batch(..., questions=V)` then draws V of them per episode next to the
action queries. The answer vocabulary is built from every answer in the file.
"""

from __future__ import annotations

import numpy as np

from halo_policy.models.text import encode_text
from halo_policy.models.text_head import AnswerVocabulary


def attach_vqa(vqa_file, data_dir, episodes, train_episodes, max_text_tokens: int) -> tuple[AnswerVocabulary, int]:
    """Fill `episodes[i].vqa` from the question file. Returns the answer vocabulary and the decoder
    length that holds the longest answer plus its end token (the text head is sized by the file).
    Raises a ValueError (naming the file) for a file made from another dataset, one with no pair
    for any training episode, or a pair whose frame is outside its episode."""
    from halo_policy.vqa.io import load_vqa

    data = load_vqa(vqa_file, data_dir)
    answers = {r.answer: encode_text(r.answer, 10_000) for r in data.records}
    vocab = AnswerVocabulary(i for ids in answers.values() for i in ids)
    answer_tokens = 1 + max(len(ids) for ids in answers.values())
    by_episode = data.by_episode()
    questions: dict[str, np.ndarray] = {}
    for e in episodes:
        e.vqa = []
        for r in by_episode.get(e.index, []):
            if not 0 <= r.query_frame < len(e.frame_steps):
                raise ValueError(f"{vqa_file}: episode {e.index} has {len(e.frame_steps)} frames, a pair asks at "
                                 f"frame {r.query_frame}")
            if r.question not in questions:
                questions[r.question] = np.asarray(encode_text(r.question, max_text_tokens) or [0], np.int64)
            e.vqa.append((r.query_frame, questions[r.question], vocab.encode(r.answer, answer_tokens)))
    if not any(e.vqa for e in train_episodes):
        raise ValueError(f"{vqa_file}: no kept question for any training episode of {data_dir}")
    return vocab, answer_tokens
