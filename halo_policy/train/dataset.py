"""Training data from a dataset directory and its feature cache: whole episodes at the memory stride.

Everything a batch needs is small once the frozen backbone's features are cached (tens of MB for 50
demonstrations), so episodes are held in RAM as float16 features plus the low-dimensional arrays, and
batches are assembled by sampling episodes and query strides.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from halo_policy.data.store import DatasetStore
from halo_policy.envs.base import CAMERAS
from halo_policy.models import batch_keys as K
from halo_policy.models.text import encode_text


@dataclass
class EpisodeArrays:
    index: int
    features: np.ndarray  # (F, C, n, f) float16
    proprio: np.ndarray  # (F, P) at the frame steps
    actions: np.ndarray  # (T, A)
    text: np.ndarray  # (L,) Qwen3 ids
    success: bool

    @property
    def num_frames(self) -> int:
        return self.features.shape[0]


def load_episodes(data_dir, cache, stride: int, max_text_tokens: int, only_successful: bool = True):
    """Read every episode's arrays; NaN or shape problems raise a ValueError naming the file."""
    store = DatasetStore(data_dir)
    out = []
    for i in store.existing_indices():
        path = store.episode_path(i)
        with store.open_episode(i) as ep:
            if only_successful and not ep.success:
                continue
            frame_steps = ep.read("frame_steps")
            if not np.array_equal(frame_steps, np.arange(len(frame_steps)) * stride):
                raise ValueError(f"{path}: frames are not every {stride} steps from 0 (frame_steps "
                                 f"{frame_steps[:4].tolist()}...); collect with the memory stride")
            proprio, actions = ep.read("proprio"), ep.read("actions")
            text = np.asarray(encode_text(ep.instruction, max_text_tokens), np.int64)
            success = bool(ep.success)
        for name, arr in (("proprio", proprio), ("actions", actions)):
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{path}: {name} holds NaN or infinite values")
        feats = np.stack([np.asarray(cache.features(i, cam)) for cam in CAMERAS], axis=1)
        if feats.shape[0] != len(frame_steps):
            raise ValueError(f"{path}: the feature cache has {feats.shape[0]} frames, the episode "
                             f"{len(frame_steps)}; rebuild it with `halo encode`")
        if not np.all(np.isfinite(feats)):
            raise ValueError(f"feature cache for {path} holds NaN or infinite values; rebuild it")
        out.append(EpisodeArrays(i, feats, proprio[frame_steps], actions, text, success))
    if not out:
        raise ValueError(f"{data_dir} has no {'successful ' if only_successful else ''}episodes to train on")
    return out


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


def make_batch(episodes, rng: np.random.Generator, stride: int, horizon: int, queries: int,
               proprio_noise: float = 0.0) -> dict[str, torch.Tensor]:
    """Pad the episodes to a common number of frames and pick up to `queries` query strides each."""
    B = len(episodes)
    Fm = max(e.num_frames for e in episodes)
    _, C, n, f = episodes[0].features.shape
    A, P = episodes[0].actions.shape[1], episodes[0].proprio.shape[1]
    Lm = max(len(e.text) for e in episodes)
    Q = min(queries, Fm)
    feats = np.zeros((B, Fm, C, n, f), np.float32)
    proprio = np.zeros((B, Fm, P), np.float32)
    stride_actions = np.zeros((B, Fm, stride, A), np.float32)
    valid = np.zeros((B, Fm), bool)
    text = np.zeros((B, Lm), np.int64)
    text_mask = np.zeros((B, Lm), bool)
    qs = np.zeros((B, Q), np.int64)
    targets = np.zeros((B, Q, horizon, A), np.float32)
    tmask = np.zeros((B, Q, horizon), bool)
    for b, e in enumerate(episodes):
        Fe, T = e.num_frames, len(e.actions)
        feats[b, :Fe] = e.features
        proprio[b, :Fe] = e.proprio
        if proprio_noise:
            proprio[b, :Fe] += rng.normal(0.0, proprio_noise, (Fe, P))
        padded = np.zeros((Fe * stride + horizon, A), np.float32)
        padded[:T] = e.actions
        stride_actions[b, :Fe] = padded[: Fe * stride].reshape(Fe, stride, A)
        valid[b, :Fe] = True
        text[b, : len(e.text)] = e.text
        text_mask[b, : len(e.text)] = True
        pick = rng.choice(Fe, size=Q, replace=Fe < Q)
        qs[b] = np.sort(pick)
        for j, s in enumerate(qs[b]):
            t0 = s * stride
            targets[b, j] = padded[t0: t0 + horizon]
            tmask[b, j] = np.arange(t0, t0 + horizon) < T
    return {K.FEATURES: torch.from_numpy(feats), K.PROPRIO: torch.from_numpy(proprio),
            K.STRIDE_ACTIONS: torch.from_numpy(stride_actions), K.FRAME_VALID: torch.from_numpy(valid),
            K.TEXT: torch.from_numpy(text), K.TEXT_MASK: torch.from_numpy(text_mask),
            K.QUERY_STRIDES: torch.from_numpy(qs), K.TARGET_ACTIONS: torch.from_numpy(targets),
            K.TARGET_MASK: torch.from_numpy(tmask)}
