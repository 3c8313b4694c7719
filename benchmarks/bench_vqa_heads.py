"""VQA heads' cost: a co-training step and greedy answering, with the text head alone, with the box
reader and copy, and with the box relation as well (models/box_copy.py).

    python benchmarks/bench_vqa_heads.py [--frames 40] [--slots 6] [--threads 1] [--out benchmarks/results/vqa_heads.json]

Synthetic episodes at the quick preset's sizes (4 episodes a step, 24 action queries and 8 questions
each, 16 tokens x 112 features per image, two cameras): timing needs only the shapes. The pointers
score every read of every memory frame, so their cost grows with frames x cameras x slots.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from halo_policy.models.policy import HaloPolicy
from halo_policy.models.registry import policy_config
from halo_policy.models.text import encode_text
from halo_policy.models.text_head import AnswerVocabulary
from halo_policy.train.dataset import EpisodeArrays, make_batch
from halo_policy.train.vqa_data import vqa_pick

N_TOKENS, FEATURE_DIM, CAMERAS, SIZE = 16, 112, 2, 64
BATCH, QUERIES, QUESTIONS = 4, 24, 8  # the quick preset's (train/loop.py)
ANSWERS = ["left", "right", "above", "below", "[10, 12, 20, 24]", "stored block x2", "frames 17-18", "3", "N/A"]
VARIANTS = {"text head": {}, "reader + copy": {"box_reader": True, "box_copy": True},
            "reader + copy + relation": {"box_reader": True, "box_copy": True, "box_relation": True}}


def episodes(frames: int, slots: int, vocab: AnswerVocabulary, max_tokens: int,
             rng: np.random.Generator) -> list[EpisodeArrays]:
    """Random features and box reads; each episode's questions ask one of ANSWERS' kinds at a random
    frame, the relation pairs with the objects' boxes in both cameras."""
    out = []
    for i in range(BATCH):
        lo = rng.uniform(0, SIZE - 12, (frames, CAMERAS, slots, 2))
        boxes = np.concatenate([lo, lo + rng.uniform(4, 12, lo.shape)], -1) / SIZE
        reads = np.concatenate([boxes.reshape(frames, CAMERAS, 4 * slots), np.ones((frames, CAMERAS, slots))], -1)
        e = EpisodeArrays(i, rng.standard_normal((frames, CAMERAS, N_TOKENS, FEATURE_DIM)).astype(np.float16),
                          np.zeros((frames, 8), np.float32), rng.uniform(-1, 1, (frames * 8, 4)).astype(np.float32),
                          np.arange(12), True, box_reads=reads.astype(np.float32))
        for j in range(QUESTIONS):
            answer = ANSWERS[j % len(ANSWERS)]
            frame = int(rng.integers(1, frames))
            relation = rng.uniform(0, SIZE, (2 * CAMERAS, 4)) if answer in ANSWERS[:4] else None
            e.vqa.append(vqa_pick(e, frame, encode_text(f"in frame {frame - 1}, where was it?", 32),
                                  vocab.encode(answer, max_tokens), f"in frame {frame - 1}",
                                  [[10, 12, 20, 24]] if answer.startswith("[") else None, relation))
        out.append(e)
    return out


def time_variant(options: dict, frames: int, slots: int, steps: int) -> dict:
    torch.manual_seed(0)
    copy = bool(options.get("box_copy"))
    vocab = AnswerVocabulary.from_answers(ANSWERS, copy=copy)
    reader = ({"box_reader_objects": tuple(f"block{k}" for k in range(slots)), "box_reader_stems": ("block",),
               "box_reader_size": SIZE} if options else {})
    policy = HaloPolicy(policy_config("halo", "quick", feature_dim=FEATURE_DIM, n_tokens=N_TOKENS,
                                      answer_vocab=len(vocab), num_cameras=CAMERAS, **reader, **options))
    policy.answer_ids.copy_(torch.tensor(vocab.ids))
    opt = torch.optim.AdamW(policy.parameters(), lr=5e-4)
    rng = np.random.default_rng(0)
    eps = episodes(frames, slots, vocab, policy.config.max_answer_tokens, rng)
    batch = make_batch(eps, rng, 8, policy.config.horizon, QUERIES, questions=QUESTIONS)
    policy.train()
    times = []
    for _ in range(steps + 1):  # the first step warms up
        t = time.perf_counter()
        loss, _ = policy(batch, vqa_weight=0.1)
        opt.zero_grad()
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - t)
    policy.eval()
    answering = []
    for _ in range(3):
        t = time.perf_counter()
        policy.answer(batch)
        answering.append(time.perf_counter() - t)
    return {"train_step_ms": 1e3 * float(np.mean(times[1:])), "answer_batch_ms": 1e3 * float(np.median(answering)),
            "questions_per_batch": BATCH * QUESTIONS, "parameters": sum(p.numel() for p in policy.parameters())}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=40, help="recorded frames per episode (quick episodes: 25-45)")
    p.add_argument("--slots", type=int, default=6, help="box reader slots per camera")
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default="benchmarks/results/vqa_heads.json")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    rows = {name: time_variant(options, args.frames, args.slots, args.steps) for name, options in VARIANTS.items()}
    reads = args.frames * CAMERAS * args.slots
    print(f"VQA heads, {BATCH} episodes x {QUESTIONS} questions, {args.frames} frames x {CAMERAS} cameras x "
          f"{args.slots} slots = {reads} reads, {args.threads} thread(s)")
    print(f"{'variant':<26}{'train step':>14}{'answer batch':>16}{'parameters':>13}")
    base = rows["text head"]["train_step_ms"]
    for name, r in rows.items():
        print(f"{name:<26}{r['train_step_ms']:>11.1f} ms{r['answer_batch_ms']:>13.1f} ms{r['parameters']:>13,}"
              f"  (x{r['train_step_ms'] / base:.2f} a step)")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"frames": args.frames, "slots": args.slots, "reads": reads, "threads": args.threads,
                               "variants": rows}, indent=2) + "\n")
    print(f"written to {out}")


if __name__ == "__main__":
    main()
