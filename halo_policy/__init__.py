"""HALO: a visuomotor policy that remembers, with its memory tasks, VQA co-training and baselines."""

import os

# offscreen rendering without a display; users may still choose osmesa or glfw themselves
os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"

# `gym.make("RetrieveObject-v1")` works after `import halo_policy`; the simulator loads with the first env
from halo_policy.suite import register_with_gymnasium  # noqa: E402

register_with_gymnasium()
