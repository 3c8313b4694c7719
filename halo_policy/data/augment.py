"""Photometric augmentation where it is affordable: at caching time, as extra feature copies.

The frozen backbone runs once per stored frame, so augmenting images at every training step would
mean running it inside the training loop. Instead `AugmentedBackbone` encodes each frame again
with a random brightness shift U(-0.1, 0.1) and contrast factor U(0.8, 1.2) (the paper's table),
once per copy; training then draws, for each episode in a batch, the clean features or one copy.
"""

from __future__ import annotations

import numpy as np

BRIGHTNESS = 0.1  # shift on [0, 1] intensities
CONTRAST = (0.8, 1.2)  # factor around each image's mean


def photometric(images, shift, factor, axes) -> np.ndarray:
    """uint8 images with a brightness `shift` and a contrast `factor` around their mean over `axes`
    (both broadcast against the images)."""
    x = np.asarray(images, dtype=np.float32) / 255.0
    mean = x.mean(axis=axes, keepdims=True)
    return (((x - mean) * factor + mean + shift).clip(0.0, 1.0) * 255.0).round().astype(np.uint8)


class AugmentedBackbone:
    """A frozen backbone seen through a seeded photometric augmentation (one cache per `copy`)."""

    def __init__(self, backbone, copy: int):
        self.backbone, self.copy = backbone, copy
        self.feature_dim = backbone.feature_dim
        self.rng = np.random.default_rng([copy, 0xA06])  # frames arrive in a fixed order: deterministic

    def identity(self) -> str:
        return f"{self.backbone.identity()}+photo{self.copy}"

    def num_tokens(self, image_size) -> int:
        return self.backbone.num_tokens(image_size)

    def augment(self, images) -> np.ndarray:
        n = len(images)
        shift = self.rng.uniform(-BRIGHTNESS, BRIGHTNESS, (n, 1, 1, 1))
        factor = self.rng.uniform(*CONTRAST, (n, 1, 1, 1))
        return photometric(images, shift, factor, axes=(1, 2, 3))

    def encode(self, images):
        return self.backbone.encode(self.augment(images))
