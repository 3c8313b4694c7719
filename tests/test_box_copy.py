"""Box copy (models/box_copy.py): answers' boxes as copy tokens, and a pointer that learns which memory
read a question asks for."""

from __future__ import annotations

import torch

from halo_policy.models import batch_keys as K
from halo_policy.models.policy import HaloPolicy
from halo_policy.models.text_head import COPY_INDEX, EOS, AnswerVocabulary
from halo_policy.vqa.families import answer_matches
from tests.test_policy import A, C, FEAT, N_TOK, P, STRIDE, tiny_config

SLOTS, SIZE = 3, 64


def test_a_copy_vocabulary_writes_each_box_as_one_token_and_decodes_the_copies_back():
    answers = ["[24, 38, 30, 45], [43, 28, 48, 33]", "[1, 2, 3, 4]", "N/A", "2"]
    vocab = AnswerVocabulary.from_answers(answers, copy=True)
    idx = vocab.encode(answers[0], 8)
    assert idx[0] == COPY_INDEX and idx[-2] == COPY_INDEX and idx[-1] == EOS and len(idx) <= 5
    assert vocab.decode(idx, ["[24, 38, 30, 45]", "[43, 28, 48, 33]"]) == answers[0]
    assert vocab.decode(vocab.encode("N/A", 8)) == "N/A"
    assert AnswerVocabulary.from_ids(vocab.ids).ids == vocab.ids
    plain = AnswerVocabulary.from_answers(answers)  # digits, as without box_copy
    assert plain.copy_index is None and plain.decode(plain.encode(answers[1], 16)) == answers[1]


def copy_question_batch(B: int, F_: int, g: torch.Generator, vocab: AnswerVocabulary):
    """Every frame holds random read boxes per camera and slot; each question, asked at the last frame
    in words that name the camera and slot, names the frame it asks about through its frame reference.
    The answer is that read's box: only a pointer to the right frame, camera and slot gets it."""
    V = 2
    lo = torch.randint(0, SIZE - 12, (B, F_, C, SLOTS, 2), generator=g).float()
    boxes = torch.cat([lo, lo + torch.randint(4, 12, (B, F_, C, SLOTS, 2), generator=g)], -1)
    reads = torch.cat([(boxes / SIZE).flatten(-2), torch.ones(B, F_, C, SLOTS)], -1)  # (B, F, C, 5 * SLOTS)
    named = torch.randint(0, F_ - 1, (B, V), generator=g)
    cam, slot = torch.randint(0, C, (B, V), generator=g), torch.randint(0, SLOTS, (B, V), generator=g)
    truth = boxes[torch.arange(B)[:, None], named, cam, slot]  # (B, V, 4)
    answer = torch.tensor(vocab.encode("[1, 2, 3, 4]", 4)).expand(B, V, -1).clone()
    copy_boxes = torch.zeros(B, V, answer.shape[-1], 4)
    copy_boxes[:, :, 0] = truth
    question = torch.stack([torch.full((B, V), 7), 10 + cam, 20 + slot, torch.full((B, V), 7)], -1)
    feats, proprio = torch.randn(B, F_, C, N_TOK, FEAT, generator=g) * 0.1, torch.zeros(B, F_, P)
    last = torch.full((B, V), F_ - 1)
    refs = torch.full((B, V, K.FRAME_REFERENCE_SLOTS), -1, dtype=torch.long)
    refs[..., 0] = named * STRIDE
    batch = {
        K.FEATURES: feats, K.PROPRIO: proprio, K.STRIDE_ACTIONS: torch.zeros(B, F_, STRIDE, A),
        K.FRAME_VALID: torch.ones(B, F_, dtype=torch.bool), K.BOX_READS: reads,
        K.TEXT: torch.ones(B, 3, dtype=torch.long), K.TEXT_MASK: torch.ones(B, 3, dtype=torch.bool),
        K.QUERY_FEATURES: feats[:, :1], K.QUERY_PROPRIO: proprio[:, :1], K.QUERY_BOX_READS: reads[:, :1],
        K.QUERY_STEPS: torch.zeros(B, 1, dtype=torch.long), K.QUERY_STRIDES: torch.zeros(B, 1, dtype=torch.long),
        K.TARGET_ACTIONS: torch.zeros(B, 1, 8, A), K.TARGET_MASK: torch.ones(B, 1, 8, dtype=torch.bool),
        K.VQA_FEATURES: feats[:, -1:].expand(B, V, -1, -1, -1), K.VQA_PROPRIO: proprio[:, -1:].expand(B, V, -1),
        K.VQA_BOX_READS: reads[:, -1:].expand(B, V, -1, -1),
        K.VQA_STEPS: last * STRIDE, K.VQA_STRIDES: last, K.VQA_FRAME_REFS: refs,
        K.VQA_QUESTION: question, K.VQA_QUESTION_MASK: torch.ones(B, V, 4, dtype=torch.bool),
        K.VQA_ANSWER: answer, K.VQA_ANSWER_MASK: torch.ones_like(answer, dtype=torch.bool),
        K.VQA_COPY_BOXES: copy_boxes,
    }
    return batch, truth


def score(policy, vocab) -> float:
    policy.eval()
    batch, truth = copy_question_batch(64, 8, torch.Generator().manual_seed(99), vocab)
    said = policy.answer(batch)
    truth_text = [[vocab.decode([COPY_INDEX], ["[" + ", ".join(str(int(v)) for v in box) + "]"]) for box in row]
                  for row in truth.tolist()]
    return sum(answer_matches("box", s, t) for rs, rt in zip(said, truth_text) for s, t in zip(rs, rt)) / truth[..., 0].numel()


def copy_policy(answers: list[str], **options) -> tuple[HaloPolicy, AnswerVocabulary]:
    """A tiny policy with the reader's 3 slots and the box copy (and `options`), and its vocabulary."""
    torch.manual_seed(0)
    vocab = AnswerVocabulary.from_answers(answers, copy=True)
    policy = HaloPolicy(tiny_config(answer_vocab=len(vocab), max_answer_tokens=4, box_reader=True, box_copy=True,
                                    box_reader_objects=("cube0", "cube1", "bin"), box_reader_stems=("cube",),
                                    box_reader_size=SIZE, **options))
    policy.answer_ids.copy_(torch.tensor(vocab.ids))
    return policy, vocab


def fit(policy: HaloPolicy, make_batch, steps: int = 300) -> dict:
    """Train on the answers alone, batches of 16 episodes of 8 frames; the last step's metrics."""
    policy.train()
    opt = torch.optim.Adam(policy.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(1)
    for _ in range(steps):
        loss, metrics = policy(make_batch(16, 8, g)[0], vqa_weight=1.0, il_weight=0.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return metrics


def test_the_pointer_learns_which_frame_camera_and_slot_a_question_asks_for():
    policy, vocab = copy_policy(["[1, 2, 3, 4]", "N/A"])
    untrained = score(policy, vocab)
    metrics = fit(policy, lambda B, F_, g: copy_question_batch(B, F_, g, vocab))
    assert "copy_acc" in metrics
    trained = score(policy, vocab)
    assert untrained <= 0.1, untrained  # 7 frames x 2 cameras x 3 slots to choose from
    assert trained >= 0.9, trained


def relation_question_batch(B: int, F_: int, g: torch.Generator, vocab: AnswerVocabulary):
    """The batch of `copy_question_batch` with other questions: each names a frame, a camera and two
    slots, and asks whether the first slot's box was left or right of the second's (centres at least
    3 px apart): only comparing those two reads answers it. The pointer targets name the two slots in
    every camera, so the relation must also learn which camera's comparison answers."""
    batch, _ = copy_question_batch(B, F_, g, vocab)
    V = batch[K.VQA_STEPS].shape[1]
    boxes = batch[K.BOX_READS][..., :4 * SLOTS].unflatten(-1, (SLOTS, 4)) * SIZE  # (B, F, C, SLOTS, 4)
    named = batch[K.VQA_FRAME_REFS][..., 0] // STRIDE
    cam = torch.randint(0, C, (B, V), generator=g)
    first = torch.randint(0, SLOTS, (B, V), generator=g)
    second = (first + torch.randint(1, SLOTS, (B, V), generator=g)) % SLOTS
    at = torch.arange(B)[:, None], named, cam
    def dx():  # centre x of the first box minus the second's
        return (boxes[(*at, first)] - boxes[(*at, second)])[..., 0::2].mean(-1)

    near = dx()
    boxes[(*at, first)] += torch.where(near.abs() < 3, 6.0 * torch.sign(near + 0.5), 0.0)[..., None] * torch.tensor([1., 0, 1, 0])
    words = [["left", "right"][int(d > 0)] for d in dx().flatten().tolist()]
    answer = torch.tensor([vocab.encode(w, 4).tolist() for w in words]).view(B, V, -1)
    reads = torch.cat([(boxes / SIZE).flatten(-2), batch[K.BOX_READS][..., 4 * SLOTS:]], -1)
    batch |= {K.BOX_READS: reads, K.QUERY_BOX_READS: reads[:, :1], K.VQA_BOX_READS: reads[:, -1:].expand(B, V, -1, -1),
              K.VQA_QUESTION: torch.stack([torch.full((B, V), 7), 10 + cam, 20 + first, 30 + second], -1),
              K.VQA_ANSWER: answer, K.VQA_ANSWER_MASK: torch.ones_like(answer, dtype=torch.bool),
              K.VQA_COPY_BOXES: torch.zeros(B, V, answer.shape[-1], 4),
              K.VQA_RELATION_BOXES: torch.stack([boxes[torch.arange(B)[:, None], named, :, slot]
                                                 for slot in (first, second)], 2)}  # (B, V, 2, C, 4)
    return batch, words


def test_the_box_relation_learns_left_or_right_of_two_reads_a_question_names():
    policy, vocab = copy_policy(["left", "right", "[1, 2, 3, 4]", "N/A"], box_relation=True)

    def accuracy() -> float:
        policy.eval()
        batch, words = relation_question_batch(64, 8, torch.Generator().manual_seed(99), vocab)
        said = [s for row in policy.answer(batch) for s in row]
        return sum(s == w for s, w in zip(said, words)) / len(words)

    untrained = accuracy()
    metrics = fit(policy, lambda B, F_, g: relation_question_batch(B, F_, g, vocab), steps=600)
    assert "relation_acc" in metrics
    trained = accuracy()
    assert untrained <= 0.65, untrained
    assert trained >= 0.9, trained  # with the copy alone, 500 steps left it at 0.52


def test_relation_targets_are_every_read_of_the_object_in_each_camera():
    """A still object read alike in every frame of a static camera: any of those reads is a right pick
    for the relation pointer in that camera, and no read of another camera or slot is."""
    from halo_policy.models.box_copy import BoxCopy

    copy = BoxCopy(8, num_cameras=2, slots=2, image_size=SIZE)
    box, other = torch.tensor([10., 10, 20, 20]), torch.tensor([40., 40, 50, 50])
    per_frame = torch.stack([other, box, box, other])  # camera 0's slots, then camera 1's
    boxes = per_frame.repeat(3, 1)[None, None]  # (1, 1, 3 frames x 4 reads, 4)
    truth = torch.zeros(1, 1, 2, 2, 4)
    truth[0, 0, 0, 0] = box  # the first object in camera 0; camera 1 and the second object unseen
    right = copy.relation_targets(truth, boxes, torch.ones(1, 1, 12, dtype=torch.bool))
    assert right[0, 0, 0, 0].nonzero().flatten().tolist() == [1, 5, 9]
    assert not right[0, 0, 0, 1].any() and not right[0, 0, 1].any()
    assert copy.read_cameras(12).tolist() == [0, 0, 1, 1] * 3


def test_the_box_relation_adds_to_the_relation_words_at_the_first_token_only():
    """Its comparison answers left/right (above/below) questions, whose answers are one word: it must
    not add noise to the other families' answers, nor to later tokens."""
    from halo_policy.models.text import encode_text

    policy, vocab = copy_policy(["left", "right", "[1, 2, 3, 4]", "N/A", "2"], box_relation=True)
    batch, _ = relation_question_batch(4, 8, torch.Generator().manual_seed(3), vocab)
    B, V = batch[K.VQA_STEPS].shape
    extra = policy._relation_logits(policy._copy_reads(batch), B, V)
    touched = extra(torch.randn(B * V, 1, policy.config.d_model)).abs().sum((0, 1)) > 0
    # above and below are not in this vocabulary: no index for them, and nothing else moves
    assert touched.nonzero().flatten().tolist() == sorted(vocab.index[encode_text(w, 1)[0]] for w in ("left", "right"))
    head = policy.text_head.eval()
    context = torch.randn(3, 5, policy.config.d_model)
    two = vocab.index[encode_text("2", 1)[0]]

    def push(states):  # a huge logit for "2"
        return torch.zeros(*states.shape[:2], len(vocab)).index_fill(-1, torch.tensor([two]), 1e4)
    tokens, _ = head.greedy(context, push)
    assert (tokens[:, 0] == two).all() and not (tokens[:, 1:] == two).any()
    answers = torch.tensor([vocab.encode("2", 4).tolist()] * 3)
    loss, accuracy, _ = head.loss(context, answers, torch.ones_like(answers, dtype=torch.bool), push)
    assert accuracy >= 0.5 and loss < 100  # "2" right at the first token; pushed at EOS too, the loss is ~5,000


def test_copy_targets_are_every_read_that_overlaps_the_true_box():
    """The copied box is all that is scored, so any visible read within IoU 0.5 of the true box is a
    right pick, whatever its frame or camera, and no other read is."""
    from halo_policy.models.box_copy import BoxCopy

    box, near, other = torch.tensor([10., 10, 20, 20]), torch.tensor([10., 11, 20, 21]), torch.tensor([40., 40, 50, 50])
    boxes = torch.stack([other, box, near, other, box, box])[None, None]  # (1, 1, 6 reads, 4)
    seen = torch.tensor([True, True, True, True, True, False])[None, None]
    right = BoxCopy.targets(box.expand(1, 1, 2, 4), boxes, seen)  # two copy positions, the same box
    assert right[0, 0, 0].nonzero().flatten().tolist() == [1, 2, 4]  # the unseen sixth read is not a pick
    ce, acc = BoxCopy.pointer_loss(torch.tensor([[0., 5, 5, 0, 5, 0]]), right[0, 0, :1])
    assert acc == 1.0 and ce < 0.05
