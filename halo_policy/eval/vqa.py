"""Answer accuracy of a co-trained run on held-out episodes (`halo eval-vqa`).

Every kept pair of the held-out episodes is asked at its frame (the policy sees its memory up to
there, the observation and the question); the greedy answer is scored with the generator's own
matcher (`halo_policy.vqa.families.answer_matches`: exact for counts and words, IoU >= 0.5 for
boxes, overlap for time frames). Two blind baselines that never look at the episode are scored on
the same pairs: the majority training answer of the pair's family, and of its exact question text.
"""

from __future__ import annotations

from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

BATCH_QUESTIONS = 64


def _majority(records, key) -> dict:
    counts: dict[Any, Counter] = defaultdict(Counter)
    for r in records:
        counts[key(r)][r.answer] += 1
    return {k: c.most_common(1)[0][0] for k, c in counts.items()}


def evaluate_vqa(run_dir, data_dir=None, vqa_file=None, progress: bool = True, weights: str = "last",
                 split: str = "val") -> dict[str, Any]:
    """Score the run's answers. `data_dir` defaults to the run's dataset (then its validation
    episodes are the held-out ones; any other dataset is held out entirely); `vqa_file` defaults to
    the run's question file. `split="train"` scores the run's own training episodes instead: set
    beside the held-out figures, it shows how much of the answering is memorised."""
    from tqdm import tqdm

    from halo_policy.data.feature_cache import open_cache
    from halo_policy.models.text import encode_text
    from halo_policy.train.checkpoint import load_policy
    from halo_policy.train.dataset import add_vqa_keys, load_episodes, make_batch
    from halo_policy.train.vqa_data import vqa_pick
    from halo_policy.vqa.families import FAMILIES, answer_matches
    from halo_policy.vqa.io import load_vqa

    from halo_policy.eval.runner import weights_file

    policy, config = load_policy(run_dir, weights_file(weights))
    if policy.text_head is None:
        raise ValueError(f"{run_dir} was trained without VQA (no text head): train it with --vqa FILE")
    d = config["data"]
    own_data = data_dir is None or Path(data_dir).resolve() == Path(d["dir"])
    if split not in ("val", "train"):
        raise ValueError(f"split must be 'val' or 'train', not {split!r}")
    if split == "train" and not own_data:
        raise ValueError(f"split 'train' scores the run's own training episodes; {data_dir} is not the "
                         f"run's dataset ({d['dir']})")
    data_dir = Path(d["dir"]) if data_dir is None else Path(data_dir)
    vqa_file = vqa_file or config.get("vqa")
    if vqa_file is None:
        raise ValueError(f"{run_dir}/config.json names no question file; pass one")
    c = policy.config
    cache = open_cache(data_dir, d["backbone"]["identity"], d["image_size"])
    episodes = load_episodes(data_dir, cache, c.stride, c.max_text_tokens)
    held_out = set(d[f"{split}_episodes"]) if own_data else {e.index for e in episodes}
    asked = load_vqa(vqa_file, data_dir).records
    records = [r for r in asked if r.episode in held_out]
    if own_data:  # the blind baselines know the training pairs only
        train_episodes = set(d["train_episodes"])
        majority_records = [r for r in asked if r.episode in train_episodes]
    else:
        majority_records = load_vqa(config["vqa"], d["dir"]).records
    if not records:
        raise ValueError(f"{vqa_file}: no kept pair for the held-out episodes {sorted(held_out)} of {data_dir}")
    by_family = _majority(majority_records, lambda r: r.family)
    by_question = _majority(majority_records, lambda r: r.question)

    by_episode = defaultdict(list)
    for r in records:
        by_episode[r.episode].append(r)
    rng = np.random.default_rng(0)
    rows = []
    bar = tqdm(total=len(records), desc="eval-vqa", unit="q", disable=not progress)
    for e in episodes:
        for start in range(0, len(by_episode.get(e.index, [])), BATCH_QUESTIONS):
            chunk = by_episode[e.index][start:start + BATCH_QUESTIONS]
            batch = make_batch([e], rng, c.stride, c.horizon, 1)
            picks = [[vqa_pick(e, r.query_frame, encode_text(r.question, c.max_text_tokens) or [0], [0], r.question)
                      for r in chunk]]
            add_vqa_keys(batch, [e], [e.features], [e.proprio], picks, c.stride)
            with torch.no_grad():
                said = policy.answer(batch)[0]
            for r, predicted in zip(chunk, said):
                rows.append({"episode": r.episode, "query_frame": r.query_frame, "family": r.family,
                             "kind": (r.spec or {}).get("kind"), "question": r.question, "answer": r.answer,
                             "predicted": predicted,
                             "correct": answer_matches(r.answer_type, predicted, r.answer),
                             "majority_family": answer_matches(r.answer_type, by_family.get(r.family, ""), r.answer),
                             "majority_question": answer_matches(r.answer_type, by_question.get(r.question, ""),
                                                                 r.answer)})
            bar.update(len(chunk))
    bar.close()
    families = {fam: _scores([x for x in rows if x["family"] == fam]) for fam in FAMILIES
                if any(x["family"] == fam for x in rows)}
    # a family mixes kinds whose blind baselines differ (HeatStove's events: the list of events by a
    # frame is nearly fixed, whether the stove had gone on is not); an LLM's pairs have no kind
    kinds = {f"{fam}/{kind}": _scores([x for x in rows if x["family"] == fam and x["kind"] == kind])
             for fam in families for kind in sorted({x["kind"] for x in rows if x["family"] == fam} - {None})}
    overall = {k: v for k, v in _scores(rows).items() if k != "pairs"}
    return {"run_dir": str(run_dir), "weights": weights, "data": str(data_dir), "vqa": str(vqa_file),
            "split": split if own_data else "all", "episodes": sorted(held_out),
            "pairs": len(rows), "overall": overall, "families": families, "kinds": kinds, "answers": rows}


def _scores(rows: list[dict]) -> dict[str, Any]:
    return {"pairs": len(rows), "accuracy": float(np.mean([x["correct"] for x in rows])),
            **{k: float(np.mean([x[k] for x in rows])) for k in ("majority_family", "majority_question")}}


def format_vqa_eval(result: dict[str, Any]) -> str:
    rows = list(result["families"].items()) + [("all", {"pairs": result["pairs"], **result["overall"]})]
    kinds = list(result.get("kinds", {}).items())
    width = max(len(name) for name, _ in rows + kinds)
    lines = []
    for title, table in (("family", rows), ("kind", kinds)):
        if not table:
            continue
        lines += ([""] if lines else []) + [f"{title:<{width}} {'pairs':>6} {'accuracy':>9} {'majority/family':>16} "
                                            f"{'majority/question':>18}"]
        lines += [f"{name:<{width}} {m['pairs']:>6} {m['accuracy']:>9.3f} {m['majority_family']:>16.3f} "
                  f"{m['majority_question']:>18.3f}" for name, m in table]
    return "\n".join(lines)
