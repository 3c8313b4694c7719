"""HALO: a visuomotor policy that remembers, with its memory tasks, VQA co-training and baselines."""

import os

# offscreen rendering without a display; users may still choose osmesa or glfw themselves
os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
