"""The default recipe: how demonstrations are recorded and how the policy is queried in closed loop,
unless a command is told otherwise. `halo collect`, `halo eval`, `halo run` and `halo bench` read it
here, so a user who types the README's commands gets the best recipe we have measured.

Chosen by closed-loop success (docs/experiments/2026-12-every-step-demonstrations-v0.md,
2026-12-returntocontainer-corrections-v0.md and 2026-12-returntocontainer-fix-v0.md; issue 34):
- frames recorded at every control step give 8x more distinct training queries from the same
  episodes (the memory still takes every 8th frame), and let the policy be queried between strides;
- corrective demonstrations (every grasp and release first heads up to 4 cm off, then corrects)
  show how to recover from a hand that is off, which clean demonstrations never do;
- queries every 4 steps correct the hand twice a stride.
On ReturnToContainer with tolerant manipulation this recipe gave halo 0.86 [0.74, 0.93] (50 episodes,
every decision right) against no_memory's 0.30. The quick training preset already trains to the end
(`presets.py`, TRAIN: no early stop).
"""

FRAME_EVERY = 1  # control steps between recorded frames (a divisor of the memory stride, 8)
CORRECTIONS = 0.04  # metres: how far off a corrective grasp or release first heads
REPLAN = 4  # control steps between closed-loop queries


def default_replan(stride: int, frame_every: int | None) -> int:
    """The recipe's query interval where the run's training frames cover its offsets, else the stride:
    a run trained on frames every 8 steps never saw a query 4 steps after a memory entry."""
    if frame_every is None or stride % REPLAN or REPLAN % int(frame_every):
        return stride
    return REPLAN
