"""Training data from a dataset directory and its feature cache: whole episodes at the memory stride.

Everything a batch needs is small once the frozen backbone's features are cached (tens of MB for 50
demonstrations), so episodes are held in RAM as float16 features plus the low-dimensional arrays, and
batches are assembled by sampling episodes and query steps.

Memory entries come from the frames at multiples of the stride. When a dataset keeps frames more
often (`halo collect --frame-every 1`), every recorded step is also a training query: its current
observation is that frame, its memory the strides before it. The closed loop only queries at the
stride; the extra queries are more supervision for the action head from the same demonstrations.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from halo_policy.data.store import DatasetStore
from halo_policy.models import batch_keys as K
from halo_policy.models.text import encode_text


@dataclass
class EpisodeArrays:
    index: int
    features: np.ndarray  # (F, C, n, f) float16, every recorded frame
    proprio: np.ndarray  # (F, P) at the recorded frames' steps
    actions: np.ndarray  # (T, A)
    text: np.ndarray  # (L,) Qwen3 ids
    success: bool
    frame_steps: np.ndarray | None = None  # (F,) control step of each frame; None: every stride
    stride: int = 8
    augmented: list = field(default_factory=list)  # photometrically augmented copies of `features`
    # VQA co-training: (frame index, question Qwen3 ids, answer indices ending in EOS) per question
    vqa: list = field(default_factory=list)
    oracle: np.ndarray | None = None  # (F, ORACLE_DIM) Task.oracle_features at each frame (oracle policy)
    keyframes: np.ndarray | None = None  # (F,) bool, envs/keyframes.py (hand_designed policy)
    memory_input: np.ndarray | None = None  # (F, C, M) baselines/memory_inputs.py (sam2act_pp, remember)
    cameras: tuple[str, ...] = ("agentview", "wrist")  # the C cameras of `features`, in order

    def __post_init__(self):
        if self.frame_steps is None:
            self.frame_steps = np.arange(self.features.shape[0]) * self.stride
        self.memory_frames = np.flatnonzero(self.frame_steps % self.stride == 0)  # the memory's frames

    @property
    def num_frames(self) -> int:
        """Memory strides (frames at multiples of the stride)."""
        return len(self.memory_frames)


def load_episodes(data_dir, cache, stride: int, max_text_tokens: int, only_successful: bool = True,
                  augmented_caches=(), oracle: bool = False, keyframes: bool = False, memory_input: str = "images"):
    """Read every episode's arrays; NaN or shape problems raise a ValueError naming the file.
    `oracle` adds each frame's privileged features (needs the episodes' task, hidden and events)."""
    store = DatasetStore(data_dir)
    out, cameras = [], None
    for i in store.existing_indices():
        path = store.episode_path(i)
        with store.open_episode(i) as ep:
            if only_successful and not ep.success:
                continue
            if cameras is None:
                cameras = list(ep.cameras)  # the policy's cameras, in this order, are the data's
            elif list(ep.cameras) != cameras:
                raise ValueError(f"{path}: cameras {list(ep.cameras)}, the dataset's first episode has {cameras}")
            frame_steps = ep.read("frame_steps")
            strided = frame_steps[frame_steps % stride == 0]
            if stride % int(ep.meta.get("frame_every", stride)) or not np.array_equal(
                    strided, np.arange(len(strided)) * stride):
                raise ValueError(f"{path}: frames must include every multiple of {stride} steps from 0 "
                                 f"(frame_steps {frame_steps[:4].tolist()}...); collect with --frame-every "
                                 f"{stride} or a divisor of it")
            proprio, actions = ep.read("proprio"), ep.read("actions")
            text = np.asarray(encode_text(ep.instruction, max_text_tokens), np.int64)
            success = bool(ep.success)
            oracle_feats = _oracle_features(path, ep, frame_steps) if oracle else None
            keys = _keyframes(path, ep, frame_steps) if keyframes else None
            vectors = _memory_input(path, ep, memory_input) if memory_input != "images" else None
        for name, arr in (("proprio", proprio), ("actions", actions)):
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{path}: {name} holds NaN or infinite values")
        feats = np.stack([np.asarray(cache.features(i, cam)) for cam in cameras], axis=1)
        if feats.shape[0] != len(frame_steps):
            raise ValueError(f"{path}: the feature cache has {feats.shape[0]} frames, the episode "
                             f"{len(frame_steps)}; rebuild it with `halo encode`")
        if not np.all(np.isfinite(feats)):
            raise ValueError(f"feature cache for {path} holds NaN or infinite values; rebuild it")
        copies = [np.stack([np.asarray(c.features(i, cam)) for cam in cameras], axis=1) for c in augmented_caches]
        out.append(EpisodeArrays(i, feats, proprio[frame_steps], actions, text, success, frame_steps, stride, copies,
                                 oracle=oracle_feats, keyframes=keys, memory_input=vectors, cameras=tuple(cameras)))
    if not out:
        raise ValueError(f"{data_dir} has no {'successful ' if only_successful else ''}episodes to train on")
    return out


def _oracle_features(path, ep, frame_steps) -> np.ndarray:
    from halo_policy.envs.registry import replay_task

    if not ep.hidden:
        raise ValueError(f"{path}: the episode records no hidden variable, so the oracle policy has no input; "
                         "it needs episodes collected in our simulated tasks")
    task = replay_task(ep.task, ep.preset, ep.hidden, ep.events)
    return np.stack([task.oracle_features(int(s)) for s in frame_steps]).astype(np.float32)


def _memory_input(path, ep, kind: str) -> np.ndarray:
    from halo_policy.baselines.memory_inputs import memory_vectors

    boxes, pixels = ep.read("object_boxes"), ep.read("object_pixels")
    if boxes.size == 0:
        raise ValueError(f"{path}: the episode has no object annotations, which the {kind!r} memory input reads")
    return memory_vectors(kind, ep.task, ep.object_names, boxes, pixels, int(ep.meta.get("image_size", 64)))


def _keyframes(path, ep, frame_steps) -> np.ndarray:
    from halo_policy.envs.keyframes import keyframes

    pixels = ep.read("object_pixels")
    if pixels.size == 0:
        raise ValueError(f"{path}: the episode has no object annotations, which the hand_designed memory's "
                         "keyframe rule reads")
    return keyframes(pixels, frame_steps, [e["step"] for e in ep.events])


def split_episodes(episodes, val_fraction: float, seed: int):
    """Train/validation split by episode, seeded."""
    order = np.random.default_rng(seed).permutation(len(episodes))
    n_val = max(1, int(round(len(episodes) * val_fraction))) if len(episodes) > 1 else 0
    val = [episodes[i] for i in sorted(order[:n_val])]
    train = [episodes[i] for i in sorted(order[n_val:])]
    return train, val


def normalization_stats(episodes) -> dict[str, np.ndarray]:
    actions = np.concatenate([e.actions for e in episodes])
    proprio = np.concatenate([e.proprio for e in episodes])
    return {"action_mean": actions.mean(0), "action_std": actions.std(0),
            "proprio_mean": proprio.mean(0), "proprio_std": proprio.std(0)}


def binary_action_dims(episodes) -> tuple[int, ...]:
    """Action dims whose every value in the data is -1 or +1 (e.g. a gripper open/close command)."""
    actions = np.concatenate([e.actions for e in episodes])
    return tuple(int(i) for i in np.flatnonzero(np.all(np.isclose(np.abs(actions), 1.0), axis=0)))


def make_batch(episodes, rng: np.random.Generator, stride: int, horizon: int, queries: int,
               proprio_noise: float = 0.0, strided_queries: bool = False, augment: bool = False,
               questions: int = 0) -> dict[str, torch.Tensor]:
    """Pad the episodes to a common number of memory strides and pick up to `queries` query steps
    each, among all recorded frames (or only the stride's, as in closed loop, if `strided_queries`).
    `augment` draws each episode's features from its clean or augmented copies. `questions` > 0
    also draws that many of each episode's VQA pairs (`add_vqa_keys`)."""
    B = len(episodes)
    Fm = max(e.num_frames for e in episodes)
    _, C, n, f = episodes[0].features.shape
    A, P = episodes[0].actions.shape[1], episodes[0].proprio.shape[1]
    Lm = max(len(e.text) for e in episodes)
    Q = min(queries, max(len(e.frame_steps) for e in episodes))
    feats = np.zeros((B, Fm, C, n, f), np.float32)
    proprio = np.zeros((B, Fm, P), np.float32)
    stride_actions = np.zeros((B, Fm, stride, A), np.float32)
    valid = np.zeros((B, Fm), bool)
    text = np.zeros((B, Lm), np.int64)
    text_mask = np.zeros((B, Lm), bool)
    q_feats = np.zeros((B, Q, C, n, f), np.float32)
    q_proprio = np.zeros((B, Q, P), np.float32)
    q_steps = np.zeros((B, Q), np.int64)
    targets = np.zeros((B, Q, horizon, A), np.float32)
    tmask = np.zeros((B, Q, horizon), bool)
    sources, noisy_all, query_frames = [], [], []
    for b, e in enumerate(episodes):
        Fe, T = e.num_frames, len(e.actions)
        noisy = e.proprio + (rng.normal(0.0, proprio_noise, e.proprio.shape) if proprio_noise else 0.0)
        source = e.features
        if augment and e.augmented:
            source = ([e.features] + e.augmented)[rng.integers(len(e.augmented) + 1)]
        sources.append(source)
        noisy_all.append(noisy)
        feats[b, :Fe] = source[e.memory_frames]
        proprio[b, :Fe] = noisy[e.memory_frames]
        padded = np.zeros((Fe * stride + horizon, A), np.float32)
        padded[:T] = e.actions
        stride_actions[b, :Fe] = padded[: Fe * stride].reshape(Fe, stride, A)
        valid[b, :Fe] = True
        text[b, : len(e.text)] = e.text
        text_mask[b, : len(e.text)] = True
        candidates = e.memory_frames if strided_queries else np.arange(len(e.frame_steps))
        pick = np.sort(rng.choice(candidates, size=Q, replace=len(candidates) < Q))
        query_frames.append(pick)
        q_feats[b] = source[pick]
        q_proprio[b] = noisy[pick]
        q_steps[b] = e.frame_steps[pick]
        for j, t0 in enumerate(q_steps[b]):
            targets[b, j] = padded[t0: t0 + horizon]
            tmask[b, j] = np.arange(t0, t0 + horizon) < T
    batch = {K.FEATURES: torch.from_numpy(feats), K.PROPRIO: torch.from_numpy(proprio),
            K.STRIDE_ACTIONS: torch.from_numpy(stride_actions), K.FRAME_VALID: torch.from_numpy(valid),
            K.TEXT: torch.from_numpy(text), K.TEXT_MASK: torch.from_numpy(text_mask),
            K.QUERY_FEATURES: torch.from_numpy(q_feats), K.QUERY_PROPRIO: torch.from_numpy(q_proprio),
            K.QUERY_STEPS: torch.from_numpy(q_steps), K.QUERY_STRIDES: torch.from_numpy(q_steps // stride),
            K.TARGET_ACTIONS: torch.from_numpy(targets), K.TARGET_MASK: torch.from_numpy(tmask)}
    if all(e.memory_input is not None for e in episodes):
        vec = np.zeros((B, Fm, *episodes[0].memory_input.shape[1:]), np.float32)
        for b, e in enumerate(episodes):
            vec[b, :e.num_frames] = e.memory_input[e.memory_frames]
        batch[K.MEMORY_INPUT] = torch.from_numpy(vec)
    if all(e.keyframes is not None for e in episodes):
        keys = np.zeros((B, Fm), bool)
        for b, e in enumerate(episodes):
            keys[b, :e.num_frames] = e.keyframes[e.memory_frames]
        batch[K.FRAME_KEY] = torch.from_numpy(keys)
    if all(e.oracle is not None for e in episodes):
        oracle = np.zeros((B, Q, episodes[0].oracle.shape[1]), np.float32)
        for b, e in enumerate(episodes):
            oracle[b] = e.oracle[query_frames[b]]
        batch[K.QUERY_ORACLE] = torch.from_numpy(oracle)
    if questions:  # drawn with replacement; an episode without pairs gets masked-out slots
        picks = [[e.vqa[j] for j in rng.integers(len(e.vqa), size=questions)] if e.vqa else [] for e in episodes]
        add_vqa_keys(batch, episodes, sources, noisy_all, picks, stride)
    return batch


def add_vqa_keys(batch: dict, episodes, sources, proprios, picks, stride: int) -> None:
    """Add the questions `picks[b]` (`train.vqa_data.VQAPick` each) of every episode,
    at their frames, from the same feature source as the episode's memory."""
    B, V = len(episodes), max(1, max(len(p) for p in picks))
    _, C, n, f = episodes[0].features.shape
    Lq = max([len(p.question) for pick in picks for p in pick] or [1])
    La = max([len(p.answer) for pick in picks for p in pick] or [1])
    feats = np.zeros((B, V, C, n, f), np.float32)
    proprio = np.zeros((B, V, proprios[0].shape[-1]), np.float32)
    steps = np.zeros((B, V), np.int64)
    question = np.zeros((B, V, Lq), np.int64)
    qmask = np.zeros((B, V, Lq), bool)
    answer = np.zeros((B, V, La), np.int64)
    amask = np.zeros((B, V, La), bool)
    refs = np.full((B, V, K.FRAME_REFERENCE_SLOTS), -1, np.int64)
    qmask[..., 0] = True  # an absent question still needs one visible token
    for b, (e, pick) in enumerate(zip(episodes, picks)):
        for v, p in enumerate(pick):
            feats[b, v] = sources[b][p.frame]
            proprio[b, v] = proprios[b][p.frame]
            steps[b, v] = e.frame_steps[p.frame]
            question[b, v, :len(p.question)], qmask[b, v, :len(p.question)] = p.question, True
            answer[b, v, :len(p.answer)], amask[b, v, :len(p.answer)] = p.answer, True
            refs[b, v] = p.frame_refs
    batch |= {K.VQA_FEATURES: torch.from_numpy(feats), K.VQA_PROPRIO: torch.from_numpy(proprio),
              K.VQA_STEPS: torch.from_numpy(steps), K.VQA_STRIDES: torch.from_numpy(steps // stride),
              K.VQA_QUESTION: torch.from_numpy(question), K.VQA_QUESTION_MASK: torch.from_numpy(qmask),
              K.VQA_ANSWER: torch.from_numpy(answer), K.VQA_ANSWER_MASK: torch.from_numpy(amask),
              K.VQA_FRAME_REFS: torch.from_numpy(refs)}
