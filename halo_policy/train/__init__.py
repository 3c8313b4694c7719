"""Training: the feature-cache dataset, the co-training loop, checkpoints, distributed."""
