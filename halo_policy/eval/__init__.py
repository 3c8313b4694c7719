"""Closed-loop evaluation of trained policies in the MuJoCo memory tasks.

`halo_policy.eval.runner.evaluate(run_dir, ...)` runs episodes on seeds disjoint from training and
returns per-episode outcomes with a summary; `halo_policy.eval.metrics` holds the Wilson interval,
`summarize` and `format_summary`.
"""
