"""Batches from episodes: memory at the stride, queries at any recorded step, targets aligned."""

from __future__ import annotations

import numpy as np

from halo_policy.models import batch_keys as K
from halo_policy.train.dataset import EpisodeArrays, make_batch

H = 6


def episode(frame_every: int, T: int = 37) -> EpisodeArrays:
    steps = np.arange(0, T, frame_every)
    feats = np.broadcast_to(steps[:, None, None, None], (len(steps), 2, 3, 4)).astype(np.float16)
    actions = np.arange(T, dtype=np.float32)[:, None].repeat(4, 1)  # action t holds the value t
    proprio = steps[:, None].repeat(8, 1).astype(np.float32)
    return EpisodeArrays(0, feats, proprio, actions, np.arange(5), True, steps)


def test_memory_uses_stride_frames_and_queries_any_step():
    ep = episode(frame_every=1)
    assert ep.num_frames == 5  # steps 0, 8, 16, 24, 32
    b = make_batch([ep], np.random.default_rng(0), 8, H, queries=30)
    np.testing.assert_array_equal(b[K.FEATURES][0, :, 0, 0, 0].numpy(), [0, 8, 16, 24, 32])
    steps = b[K.QUERY_STEPS][0].numpy()
    assert (steps % 8 != 0).any()  # off-stride queries are used in training
    np.testing.assert_array_equal(b[K.QUERY_STRIDES][0].numpy(), steps // 8)
    np.testing.assert_array_equal(b[K.QUERY_FEATURES][0, :, 0, 0, 0].numpy(), steps)  # its own frame
    for j, t in enumerate(steps):
        valid = b[K.TARGET_MASK][0, j].numpy()
        np.testing.assert_array_equal(b[K.TARGET_ACTIONS][0, j, valid, 0].numpy(), np.arange(t, t + H)[valid])
        assert valid.sum() == min(H, 37 - t)
    # the actions written into memory after frame j are steps 8j .. 8j+7
    np.testing.assert_array_equal(b[K.STRIDE_ACTIONS][0, 1, :, 0].numpy(), np.arange(8, 16))


def test_strided_queries_match_the_closed_loop():
    for frame_every in (1, 8):
        b = make_batch([episode(frame_every)], np.random.default_rng(1), 8, H, queries=5, strided_queries=True)
        assert (b[K.QUERY_STEPS] % 8 == 0).all()


def test_photometric_copies_are_seeded_and_used_only_when_augmenting():
    from halo_policy.data.augment import AugmentedBackbone

    class Mean:  # a stand-in trunk: the per-image mean intensity is all it reports
        feature_dim = 1

        def identity(self):
            return "mean"

        def num_tokens(self, size):
            return 1

        def encode(self, images):
            import torch

            return torch.as_tensor(np.asarray(images, np.float32).mean(axis=(1, 2, 3))).view(-1, 1, 1)

    images = np.random.default_rng(0).integers(60, 200, (6, 8, 8, 3), dtype=np.uint8)
    a, b = AugmentedBackbone(Mean(), 0), AugmentedBackbone(Mean(), 0)
    np.testing.assert_array_equal(a.encode(images), b.encode(images))  # same copy, same augmentation
    assert not np.allclose(AugmentedBackbone(Mean(), 1).encode(images), Mean().encode(images))
    assert a.identity() == "mean+photo0"

    ep = episode(frame_every=8)
    ep.augmented = [ep.features + np.float16(1000)]
    plain = make_batch([ep], np.random.default_rng(0), 8, H, queries=5)
    assert float(plain[K.FEATURES].max()) < 1000
    drawn = {float(make_batch([ep], np.random.default_rng(s), 8, H, queries=5, augment=True)[K.FEATURES].max()) > 999
             for s in range(8)}
    assert drawn == {True, False}  # both the clean features and the copy are drawn


def test_binary_action_dims_are_found_in_the_data():
    from halo_policy.train.dataset import binary_action_dims

    class E:
        def __init__(self, a):
            self.actions = a

    a = np.zeros((5, 4), np.float32)
    a[:, 0] = np.linspace(-1, 1, 5)
    a[:, 3] = [1, -1, -1, 1, 1]
    a[:, 2] = 1.0
    assert binary_action_dims([E(a), E(a)]) == (2, 3)
