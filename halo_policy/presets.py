"""Every preset in one place: what `--preset quick` and `--preset paper` mean for each stage.

`quick` fits minutes on a 2-core CPU; `paper` follows the paper's Appendix. The tasks' own sizes per
preset (episode lengths, delays, numbers of objects) stay with each task (`envs/tasks/*.py`): they
are part of the task's definition.
"""

NAMES = ("quick", "paper")

# PolicyConfig fields: `paper` follows the paper's depth (4 local + 2 retrieval layers, 4 heads).
# quick: no dropout (bernoulli sampling cost ~25% of a CPU step); paper: 0.1
MODEL = {"quick": dict(d_model=128, dropout=0.0), "paper": dict(d_model=256, dropout=0.1)}

# TrainConfig fields over its defaults (the paper's table). quick uses small batches and trains to
# the end: on RetrieveObject, batch 16 (900 updates in the budget) never learned the memory decision;
# at batch 4 the closed loop kept improving long after the validation l1 stopped (best-validation
# weights of epoch 94: 0.00 success; last, epoch 337: 0.30). It never stops early, whatever --epochs
# says: on ReturnToContainer a training whose best validation l1 came at epoch 28 stopped at 328 with
# 0.44 success; the same seed trained to 600 epochs gave 0.90
TRAIN = {
    "quick": dict(batch_size=4, epochs=300, warmup_epochs=10, early_stop_epochs=0, queries_per_episode=24,
                  max_minutes=20.0),
    "paper": {},
}

# `halo run`: demonstrations per task, training minutes per policy, evaluation episodes
JOB = {
    "quick": {"episodes": 10, "train_minutes": 3.0, "eval_episodes": 10},
    "paper": {"episodes": 50, "train_minutes": 0.0, "eval_episodes": 50},
}

# `halo bench`: demonstrations per task, training minutes per cell (0: no limit, the quick TRAIN preset's
# 300 epochs decide), evaluation episodes, cells at a time. A wall-clock budget made a cell's epochs
# depend on the machine's load: at 10 minutes, beside another cell and a test suite, halo trained 54
# of 300 epochs and reached 0.00 on RetrieveObject-v1 (0.50 at 300). Measured 2026-12-24 on 2 cores:
# 300-epoch cells train in 7-15 minutes two at a time, so the 25 quick cells take about 2.5 hours
# (docs/experiments/2026-12-24-bench-v1.md)
BENCH = {
    "quick": {"episodes": 50, "train_minutes": 0.0, "eval_episodes": 50, "jobs": 2},
    "paper": {"episodes": 50, "train_minutes": 0.0, "eval_episodes": 50, "jobs": 1},
}


def check(preset: str) -> str:
    """`preset`, or a ValueError naming the known ones."""
    if preset not in NAMES:
        raise ValueError(f"unknown preset {preset!r}; choose one of {', '.join(NAMES)}")
    return preset
