"""The VQA text head: vocabulary round trip, and an answer only the memory holds is learned through it."""

from __future__ import annotations

import numpy as np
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
    vocab = AnswerVocabulary.from_answers(answers)
    for a in answers:
        idx = vocab.encode(a, 24)
        assert idx[-1] == EOS and EOS not in idx[:-1]
        assert vocab.decode(idx) == a
    with pytest.raises(ValueError, match="max_answer_tokens"):
        vocab.encode("[12, 30, 20, 41]", 8)
    assert len(vocab) == 1 + len({i for a in answers for i in encode_text(a, 16)})


def memory_question_batch(B, F_, g, vocab, opposite_question: str | None = None, named_frames=False):
    """Episodes whose answer is planted only in frame 0's features; questions asked at the last frames,
    beyond the local window, with the same question text every time. `opposite_question="swapped"`:
    the second question, at the same frame, has the same words in another order and asks for the
    other answer. `named_frames`:
    every frame but the last holds its own answer, and each question (asked at the last frame, in
    the same words) names the frame it asks about only through its frame reference."""
    label = torch.randint(0, 2, (B,), generator=g)
    feats = torch.randn(B, F_, C, N_TOK, FEAT, generator=g) * 0.1
    V = 2
    if named_frames:
        labels = torch.randint(0, 2, (B, F_), generator=g)
        feats[..., 0] += (labels.float() * 2 - 1)[:, :, None, None] * 3.0
        named = torch.randint(0, F_ - 1, (B, V), generator=g)
        wanted = labels.gather(1, named)
    else:
        feats[:, 0, :, :, 0] += (label.float() * 2 - 1)[:, None, None] * 3.0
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
    if opposite_question == "swapped":  # the same words in another order ("burner left of the button?")
        question[:, 0], question[:, 1] = torch.tensor([9, 7, 11, 7]), torch.tensor([11, 7, 9, 7])
    # the opposite question comes at the same frame, so its time does not tell it apart either
    v_frames = torch.tensor([F_ - 1, F_ - 1] if opposite_question or named_frames else [F_ - 2, F_ - 1])
    proprio = torch.zeros(B, F_, P)
    refs = torch.full((B, V, K.FRAME_REFERENCE_SLOTS), -1, dtype=torch.long)
    if named_frames:
        refs[..., 0] = named * STRIDE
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
        K.VQA_ANSWER: ans, K.VQA_ANSWER_MASK: amask, K.VQA_FRAME_REFS: refs,
    }, wanted


def train_and_score(use_memory: bool, steps: int = 150, opposite_question: str | None = None,
                    named_frames: bool = False, **config) -> float:
    torch.manual_seed(0)
    vocab = AnswerVocabulary.from_answers(ANSWERS)
    policy = HaloPolicy(tiny_config(use_memory=use_memory, answer_vocab=len(vocab), max_answer_tokens=4, **config))
    opt = torch.optim.Adam(policy.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(1)
    for _ in range(steps):
        batch, _ = memory_question_batch(16, 8, g, vocab, opposite_question, named_frames)
        loss, metrics = policy(batch, vqa_weight=1.0, il_weight=0.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
    policy.eval()
    batch, wanted = memory_question_batch(64, 8, torch.Generator().manual_seed(99), vocab, opposite_question,
                                          named_frames)
    policy.answer_ids.copy_(torch.tensor(vocab.ids))
    said = policy.answer(batch)  # (B, V) strings
    return sum(s == ANSWERS[int(y)] for row, ys in zip(said, wanted) for s, y in zip(row, ys)) / wanted.numel()


def test_memory_only_answer_is_learned_through_retrieval_and_not_without_memory():
    with_memory = train_and_score(True)
    without = train_and_score(False)
    assert with_memory >= 0.95, with_memory
    assert without <= 0.75, without  # chance is 0.5: the current frames carry nothing


def test_the_question_word_order_reaches_the_answer():
    # "was the burner left of the button?" and "was the button left of the burner?" want opposite
    # answers in the same words: only the token positions tell them apart (the positions once
    # started 50 times smaller than the token embeddings, and this stayed at 0.5 after 500 steps)
    assert train_and_score(True, steps=300, opposite_question="swapped") >= 0.95


@pytest.mark.parametrize("frame_refs", [True, False])
def test_a_question_reaches_the_frame_it_names_only_through_its_frame_reference(frame_refs):
    # the same episodes and the same question words; only the frame the question names differs. With
    # frame references the named frame's time code enters the question (and its gradient reaches the
    # projections); without them the two batches are one and the same to the network. (A learning
    # version, trained 2000 steps from scratch, reached 0.95 on some machines and 0.69 on others: the
    # outcome of that small training hung on the floating-point order of its kernels.)
    torch.manual_seed(0)
    vocab = AnswerVocabulary.from_answers(ANSWERS)
    policy = HaloPolicy(tiny_config(use_memory=True, answer_vocab=len(vocab), max_answer_tokens=4,
                                    frame_refs=frame_refs))
    batch, _ = memory_question_batch(4, 8, torch.Generator().manual_seed(3), vocab, named_frames=True)
    other, refs = dict(batch), batch[K.VQA_FRAME_REFS].clone()
    refs[..., 0] = (refs[..., 0] + STRIDE) % (7 * STRIDE)  # the next frame named (the other slots stay unused)
    other[K.VQA_FRAME_REFS] = refs
    loss, _ = policy(batch, vqa_weight=1.0, il_weight=0.0)
    differs = not torch.equal(loss.detach(), policy(other, vqa_weight=1.0, il_weight=0.0)[0].detach())
    assert differs == frame_refs
    if frame_refs:
        loss.backward()
        assert float(policy.frame_ref_proj[0].weight.grad.abs().sum()) > 0  # the slot these questions use


def test_frame_references_give_the_steps_of_the_frames_a_question_names():
    from halo_policy.train.vqa_data import frame_reference_steps

    steps = np.arange(12) * 8  # the episode's recorded frames, every 8th control step
    assert frame_reference_steps("By frame 10, how many frames had passed since the stove was turned on?",
                                 steps).tolist() == [80, -1]
    assert frame_reference_steps("Was the stove on during frames 3-9?", steps).tolist() == [24, 72]
    assert frame_reference_steps("In Frame 2, frame 5 and frame 7?", steps).tolist() == [16, 40]  # the first two
    assert frame_reference_steps("When did the stove turn on? Was cover 1 lifted?", steps).tolist() == [-1, -1]
    assert frame_reference_steps("In frame 40, where was the pot?", steps).tolist() == [-1, -1]  # not recorded
