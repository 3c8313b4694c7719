"""The VQA text head: vocabulary round trip, and an answer only the memory holds is learned through it."""

from __future__ import annotations

import pytest
import torch

from halo_policy.models import batch_keys as K
from halo_policy.models.policy import HaloPolicy
from halo_policy.models.text import encode_text
from halo_policy.models.text_head import EOS, AnswerVocabulary
from tests.test_policy import A, C, FEAT, N_TOK, P, STRIDE, tiny_config

ANSWERS = ["left", "right"]


def test_answer_vocabulary_round_trip():
    answers = ["left", "[12, 30, 20, 41]", "frames 3-9", "N/A", "2"]
    vocab = AnswerVocabulary.from_answers(answers, 24)
    for a in answers:
        idx = vocab.encode(a, 24)
        assert idx[-1] == EOS and EOS not in idx[:-1]
        assert vocab.decode(idx) == a
    with pytest.raises(ValueError, match="max_answer_tokens"):
        vocab.encode("[12, 30, 20, 41]", 8)
    assert len(vocab) == 1 + len({i for a in answers for i in encode_text(a, 16)})


def memory_question_batch(B, F_, g, vocab, opposite_question=False):
    """Episodes whose answer is planted only in frame 0's features; questions asked at the last frames,
    beyond the local window, with the same question text every time. `opposite_question`: the second
    question, at the same frame, has other words and asks for the other answer."""
    label = torch.randint(0, 2, (B,), generator=g)
    feats = torch.randn(B, F_, C, N_TOK, FEAT, generator=g) * 0.1
    feats[:, 0, :, :, 0] += (label.float() * 2 - 1)[:, None, None] * 3.0
    V = 2
    wanted = torch.stack([label, 1 - label if opposite_question else label], dim=1)  # (B, V)
    encoded = [torch.as_tensor(vocab.encode(a, 4)) for a in ANSWERS]
    La = max(len(a) for a in encoded)
    ans = torch.zeros(B, V, La, dtype=torch.long)
    amask = torch.zeros(B, V, La, dtype=torch.bool)
    for b in range(B):
        for v in range(V):
            a = encoded[int(wanted[b, v])]
            ans[b, v, :len(a)], amask[b, v, :len(a)] = a, True
    question = torch.full((B, V, 4), 7)
    if opposite_question:
        question[:, 1] = torch.tensor([9, 7, 11, 7])
    # the opposite question comes at the same frame, so its time does not tell it apart either
    v_frames = torch.tensor([F_ - 1, F_ - 1] if opposite_question else [F_ - 2, F_ - 1])
    proprio = torch.zeros(B, F_, P)
    return {
        K.FEATURES: feats, K.PROPRIO: proprio, K.STRIDE_ACTIONS: torch.zeros(B, F_, STRIDE, A),
        K.FRAME_VALID: torch.ones(B, F_, dtype=torch.bool),
        K.TEXT: torch.ones(B, 3, dtype=torch.long), K.TEXT_MASK: torch.ones(B, 3, dtype=torch.bool),
        K.QUERY_FEATURES: feats[:, :1], K.QUERY_PROPRIO: proprio[:, :1],
        K.QUERY_STEPS: torch.zeros(B, 1, dtype=torch.long), K.QUERY_STRIDES: torch.zeros(B, 1, dtype=torch.long),
        K.TARGET_ACTIONS: torch.zeros(B, 1, 8, A), K.TARGET_MASK: torch.ones(B, 1, 8, dtype=torch.bool),
        K.VQA_FEATURES: feats[:, v_frames], K.VQA_PROPRIO: proprio[:, v_frames],
        K.VQA_STEPS: (v_frames * STRIDE).expand(B, V).clone(), K.VQA_STRIDES: v_frames.expand(B, V).clone(),
        K.VQA_QUESTION: question, K.VQA_QUESTION_MASK: torch.ones(B, V, 4, dtype=torch.bool),
        K.VQA_ANSWER: ans, K.VQA_ANSWER_MASK: amask,
    }, wanted


def train_and_score(use_memory: bool, steps: int = 150, opposite_question: bool = False, **config) -> float:
    torch.manual_seed(0)
    vocab = AnswerVocabulary.from_answers(ANSWERS, 4)
    policy = HaloPolicy(tiny_config(use_memory=use_memory, answer_vocab=len(vocab), max_answer_tokens=4, **config))
    opt = torch.optim.Adam(policy.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(1)
    for _ in range(steps):
        batch, _ = memory_question_batch(16, 8, g, vocab, opposite_question)
        loss, metrics = policy(batch, vqa_weight=1.0, il_weight=0.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
    policy.eval()
    batch, wanted = memory_question_batch(64, 8, torch.Generator().manual_seed(99), vocab, opposite_question)
    answers = policy.answer(batch)  # (B, V, L)
    said = [[vocab.decode(a) for a in per_episode] for per_episode in answers.tolist()]
    return sum(s == ANSWERS[int(y)] for row, ys in zip(said, wanted) for s, y in zip(row, ys)) / wanted.numel()


def test_memory_only_answer_is_learned_through_retrieval_and_not_without_memory():
    with_memory = train_and_score(True)
    without = train_and_score(False)
    assert with_memory >= 0.95, with_memory
    assert without <= 0.75, without  # chance is 0.5: the current frames carry nothing


def test_the_question_words_reach_the_answer_through_several_text_tokens():
    # the same memory, two questions wanting opposite answers: right only if the words get through
    assert train_and_score(True, opposite_question=True, text_tokens=3) >= 0.95
